"""Cost-volume modulation (paper Eq. 4 and 6) against the formula, hint downsampling, stage selection."""

from __future__ import annotations

import math

import pytest
import torch

from mvg.modulation import (
    GuidanceConfig,
    downsample_hints,
    gaussian_width,
    guide_volume,
    modulate_volume,
    modulation_factor,
)

K = 10.0


def variance_formula(dz: float, c: float, k: float = K) -> float:
    return k * (1.0 - math.exp(-(dz**2) / (2 * c**2)))


def similarity_formula(dz: float, c: float, k: float = K) -> float:
    return k * math.exp(-(dz**2) / (2 * c**2))


@pytest.mark.parametrize("form", ["variance", "similarity"])
@pytest.mark.parametrize("c", [1.0, 0.25, 7.0])
def test_factor_at_zero_one_and_three_widths(form: str, c: float) -> None:
    hint = 100.0
    offsets = [0.0, c, -c, 3 * c, -3 * c]
    hypotheses = torch.tensor([hint + o for o in offsets], dtype=torch.float64)[None, :, None, None]
    hints = torch.full((1, 1, 1, 1), hint, dtype=torch.float64)
    factor = modulation_factor(hypotheses, hints, k=K, width=c, form=form)  # type: ignore[arg-type]
    formula = variance_formula if form == "variance" else similarity_formula
    expected = torch.tensor([formula(o, c) for o in offsets], dtype=torch.float64)
    torch.testing.assert_close(factor[0, :, 0, 0], expected, rtol=1e-12, atol=1e-12)
    # Known numbers (reference-implementation.md 6.1): 0 / 3.93 / 9.89 and 10 / 6.07 / 0.11.
    known = [0.0, 3.935, 9.889] if form == "variance" else [10.0, 6.065, 0.111]
    torch.testing.assert_close(factor[0, [0, 1, 3], 0, 0], torch.tensor(known, dtype=torch.float64), atol=1e-3, rtol=0)


@pytest.mark.parametrize("form", ["variance", "similarity"])
def test_pixels_without_hints_are_untouched_exactly(form: str) -> None:
    gen = torch.Generator().manual_seed(1)
    volume = torch.rand(2, 3, 5, 4, 6, generator=gen)
    hypotheses = torch.linspace(1.0, 5.0, 5)[None, :, None, None].expand(2, 5, 4, 6)
    hints = torch.zeros(2, 1, 4, 6)
    hints[0, 0, 1, 2] = 2.0
    out = modulate_volume(volume, hypotheses, hints, k=K, width=1.0, form=form)  # type: ignore[arg-type]
    untouched = torch.ones(2, 4, 6, dtype=torch.bool)
    untouched[0, 1, 2] = False
    assert torch.equal(out.permute(0, 3, 4, 1, 2)[untouched], volume.permute(0, 3, 4, 1, 2)[untouched])
    # The hinted pixel: every channel is multiplied by the same per-hypothesis factor.
    formula = variance_formula if form == "variance" else similarity_formula
    factor = torch.tensor([formula(z - 2.0, 1.0) for z in range(1, 6)])
    torch.testing.assert_close(out[0, :, :, 1, 2], volume[0, :, :, 1, 2] * factor)
    # 4-D volumes (no channel axis) are modulated the same way.
    out4 = modulate_volume(volume[:, 0], hypotheses, hints, k=K, width=1.0, form=form)  # type: ignore[arg-type]
    torch.testing.assert_close(out4, out[:, 0])


def test_inplace_modulation_matches_and_reuses_the_volume() -> None:
    volume = torch.rand(1, 2, 4, 3, 3)
    hypotheses = torch.arange(1.0, 5.0)[None, :, None, None]
    hints = torch.zeros(1, 1, 3, 3)
    hints[0, 0, 0, 0] = 2.5
    expected = modulate_volume(volume, hypotheses, hints, k=K, width=1.0, form="variance")
    out = modulate_volume(volume, hypotheses, hints, k=K, width=1.0, form="variance", inplace=True)
    assert out.data_ptr() == volume.data_ptr()
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_half_precision_volume_keeps_its_dtype() -> None:
    volume = torch.rand(1, 2, 4, 3, 3).half()
    hints = torch.full((1, 1, 3, 3), 2.0)
    out = modulate_volume(volume, torch.arange(1.0, 5.0)[None, :, None, None], hints, k=K, width=1.0, form="variance")
    assert out.dtype == torch.float16


def test_nearest_downsampling_keeps_the_lattice_only() -> None:
    hints = torch.zeros(1, 1, 8, 8)
    hints[0, 0, 4, 4] = 3.0  # on the (4i, 4j) lattice
    hints[0, 0, 1, 2] = 5.0  # off it: discarded
    hints[0, 0, 7, 3] = 6.0  # off it: discarded
    out = downsample_hints(hints, (2, 2), "nearest")
    torch.testing.assert_close(out, torch.tensor([[[[0.0, 0.0], [0.0, 3.0]]]]))


def test_sparse_downsampling_keeps_the_nearest_hint_of_each_block() -> None:
    hints = torch.zeros(1, 1, 8, 8)
    hints[0, 0, 1, 2] = 5.0
    hints[0, 0, 3, 0] = 4.0  # same block, nearer: kept
    hints[0, 0, 7, 5] = 6.0  # alone in its block
    out = downsample_hints(hints, (2, 2), "sparse")
    torch.testing.assert_close(out, torch.tensor([[[[4.0, 0.0], [0.0, 6.0]]]]))
    assert downsample_hints(hints, (8, 8), "sparse") is hints  # factor 1: unchanged


def test_downsampling_rejects_non_integer_factors() -> None:
    with pytest.raises(ValueError, match="size"):
        downsample_hints(torch.zeros(1, 1, 8, 8), (3, 3))
    with pytest.raises(ValueError, match="hints"):
        downsample_hints(torch.zeros(1, 8, 8), (2, 2))


def test_gradcheck_through_guide_volume() -> None:
    gen = torch.Generator().manual_seed(2)
    volume = torch.rand(1, 2, 4, 2, 4, generator=gen, dtype=torch.float64).requires_grad_(True)
    hypotheses = torch.linspace(1.0, 2.5, 4, dtype=torch.float64)[None, :, None, None]
    hints = torch.zeros(1, 1, 4, 8, dtype=torch.float64)
    hints[0, 0, 0, 0] = 1.4
    hints[0, 0, 3, 5] = 2.2
    for form in ("variance", "similarity"):

        def fn(v: torch.Tensor, form: str = form) -> torch.Tensor:
            config = GuidanceConfig()
            return guide_volume(
                v, hypotheses, hints, config=config, stage=1, form=form, interval=0.5  # type: ignore[arg-type]
            )

        assert torch.autograd.gradcheck(fn, (volume,))


def test_guide_volume_selects_stages() -> None:
    volume = torch.rand(1, 1, 3, 2, 2)
    hypotheses = torch.tensor([1.0, 2.0, 3.0])[None, :, None, None]
    hints = torch.full((1, 1, 4, 4), 2.0)
    config = GuidanceConfig(stages=(2,))
    assert guide_volume(volume, hypotheses, hints, config=config, stage=1, form="variance", interval=1.0) is volume
    guided = guide_volume(volume, hypotheses, hints, config=config, stage=2, form="variance", interval=1.0)
    expected = volume[0, 0, :, 0, 0] * torch.tensor([3.9347, 0.0, 3.9347])
    torch.testing.assert_close(guided[0, 0, :, 0, 0], expected, atol=1e-4, rtol=0)
    assert guide_volume(volume, hypotheses, None, config=config, stage=2, form="variance", interval=1.0) is volume
    assert guide_volume(volume, hypotheses, hints, config=None, stage=2, form="variance", interval=1.0) is volume
    no_hints = torch.zeros_like(hints)
    zero = guide_volume(volume, hypotheses, no_hints, config=config, stage=2, form="variance", interval=1.0)
    assert torch.equal(zero, volume)


@pytest.mark.parametrize(
    ("units", "kwargs", "width"),
    [
        ("depth", {}, 0.5),
        ("interval", {"interval": 4.0}, 2.0),
        ("interval", {"interval": torch.tensor([4.0, 8.0])}, torch.tensor([2.0, 4.0])),
        ("range", {"depth_range": torch.tensor([100.0, 200.0])}, torch.tensor([50.0, 100.0])),
    ],
)
def test_width_units(units: str, kwargs: dict, width: float | torch.Tensor) -> None:
    config = GuidanceConfig(c=0.5, c_units=units)  # type: ignore[arg-type]
    got = gaussian_width(config, **kwargs)
    if isinstance(width, torch.Tensor):
        torch.testing.assert_close(got, width[:, None, None, None])
    else:
        assert got == width
    # The factor one width away from the hint is the formula's value at 1 c, in every sample.
    batch = 2
    w = width if isinstance(width, torch.Tensor) else torch.full((batch,), width)
    hypotheses = (10.0 + w)[:, None, None, None]  # [B, 1, 1, 1]: one hypothesis per sample, z* + c
    hints = torch.full((batch, 1, 1, 1), 10.0)
    volume = torch.ones(batch, 1, 1, 1, 1)
    out = guide_volume(volume, hypotheses, hints, config=config, stage=1, form="variance", **kwargs)
    torch.testing.assert_close(out.flatten(), torch.full((batch,), variance_formula(1.0, 1.0)))


def test_per_pixel_interval() -> None:
    config = GuidanceConfig(c=1.0, c_units="interval")
    interval = torch.tensor([[[[1.0, 2.0]]]])  # [B, 1, h, w]
    hypotheses = torch.tensor([[[[11.0, 12.0]]]])  # z* + one interval at each pixel
    hints = torch.full((1, 1, 1, 2), 10.0)
    volume = torch.ones(1, 1, 1, 1, 2)
    out = guide_volume(volume, hypotheses, hints, config=config, stage=1, form="variance", interval=interval)
    torch.testing.assert_close(out.flatten(), torch.full((2,), variance_formula(1.0, 1.0)))


def test_missing_scale_is_an_error() -> None:
    with pytest.raises(ValueError, match="interval"):
        gaussian_width(GuidanceConfig(c_units="interval"))
    with pytest.raises(ValueError, match="depth_range"):
        gaussian_width(GuidanceConfig(c_units="range"))


def test_config_validation_and_round_trip() -> None:
    for bad in ({"k": 0.0}, {"c": -1.0}, {"c_units": "mm"}, {"downsample": "max"}, {"stages": (0,)}, {"stages": ()}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GuidanceConfig(**bad)  # type: ignore[arg-type]
    config = GuidanceConfig(k=5.0, c=0.01, c_units="range", downsample="nearest", stages=(3, 1, 1))
    assert config.stages == (1, 3)
    assert config.guides(1) and config.guides(3) and not config.guides(2)
    assert GuidanceConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown keys"):
        GuidanceConfig.from_dict({"height": 10})
    reference = GuidanceConfig.reference()
    assert (reference.k, reference.c, reference.c_units, reference.downsample) == (10.0, 1.0, "depth", "nearest")


def test_unknown_form_is_an_error() -> None:
    with pytest.raises(ValueError, match="form"):
        ones = torch.ones(1, 1, 1, 1)
        modulation_factor(ones, ones, k=K, width=1.0, form="peak")  # type: ignore[arg-type]
