"""Hints made inside DataLoader workers by the Rust core: wiring against mvg.hints called directly,
determinism across runs, workers and epochs, fixed evaluation hints, and real data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Subset

from mvg import hints as hint_core
from mvg.data import MVSDataset, RGBDSequenceDataset, io, synth
from mvg.data.sample import HINT_AUGMENT_STREAM, HintAugment


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("loader")
    synth.write_synth_dataset(path, num_scenes=3, num_views=4, height=48, width=64, seed=7)
    return path


def _all_hints(dataset, workers: int) -> torch.Tensor:
    loader = DataLoader(dataset, batch_size=2, shuffle=False, num_workers=workers)
    return torch.cat([batch["hints"] for batch in loader])


def _expected(root, ds, index, guidance, epoch=0, *, compat=None, density=None, noise=0.0, outliers=0.0):
    """The sample's hints computed here with mvg.hints on the scene files (no resize at 48x64)."""
    density = ds.hint_options.density if density is None else density
    ref = ds.samples[index]
    scene_dir = root / ds.scenes[ref.scene].name
    ids = [ref.ref, *ref.sources[: ds.num_views - 1]]
    depths = np.stack([io.read_pfm(scene_dir / "depths" / f"{v:08d}.pfm") for v in ids])
    cams = [io.read_cam_file(scene_dir / "cams" / f"{v:08d}_cam.txt") for v in ids]
    seed = hint_core.derive_seed(ds.seed, epoch, index)
    if guidance == "g":
        return hint_core.sample_hints(depths[:1], density, seed=seed, noise=noise, outliers=outliers)[0]
    sampled = hint_core.sample_hints(depths, density, seed=seed, noise=noise, outliers=outliers)
    return hint_core.aggregate_hints(
        sampled,
        np.stack([c.intrinsics for c in cams]),
        np.stack([c.cam_from_world for c in cams]),
        filter="occlusion" if guidance == "fmvg" else None,
        compat=compat,
    )


@pytest.mark.parametrize("guidance", ["g", "mvg", "fmvg"])
def test_hints_are_those_of_the_core(root, guidance):
    ds = MVSDataset(root, guidance=guidance, density=0.1, num_views=3, stride=16, seed=5)
    for index in (0, 7):
        hints = ds[index]["hints"][0].numpy()
        np.testing.assert_array_equal(hints, _expected(root, ds, index, guidance))
        assert np.count_nonzero(hints) > 50
    sample = ds[3]
    on = sample["hints"][0] > 0
    if guidance == "g":  # the reference's own GT depth, ~density of its valid pixels
        assert torch.equal(sample["hints"][0][on], sample["depth"][on])
        assert 0.07 < on.sum().item() / sample["mask"].sum().item() < 0.13


@pytest.mark.parametrize("guidance", ["mvg", "fmvg"])
def test_compat_reference_hints_are_those_of_the_core(root, guidance):
    ds = MVSDataset(root, guidance=guidance, density=0.1, num_views=3, stride=16, seed=5, hint_compat="reference")
    ours = MVSDataset(root, guidance=guidance, density=0.1, num_views=3, stride=16, seed=5)
    differs = 0
    for index in (0, 7):
        hints = ds[index]["hints"][0].numpy()
        np.testing.assert_array_equal(hints, _expected(root, ds, index, guidance, compat="reference"))
        differs += int(np.count_nonzero(hints != ours[index]["hints"][0].numpy()))
    assert differs > 0  # the authors' rules (last writer, sources overwrite) give other maps


def test_hint_augment_draws_per_sample(root):
    augment = {"density": (0.02, 0.2), "empty": 0.3, "noise": (0.0, 0.02), "outliers": (0.0, 0.05)}
    ds = MVSDataset(root, guidance="fmvg", num_views=3, stride=16, seed=5, hint_augment=augment)
    spec = HintAugment(**augment)
    counts = []
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for index in range(len(ds)):
            rng = np.random.default_rng(hint_core.derive_seed(5, epoch, index, HINT_AUGMENT_STREAM))
            density, noise, outliers, pattern = spec.draw(rng)
            assert pattern is None  # no patterns given: the options' own
            hints = ds[index]["hints"][0].numpy()
            expected = _expected(root, ds, index, "fmvg", epoch, density=density, noise=noise, outliers=outliers)
            np.testing.assert_array_equal(hints, expected)
            counts.append(np.count_nonzero(hints))
    assert counts.count(0) >= 2  # some samples have no hints at all
    assert max(counts) > 3 * min(c for c in counts if c > 0)  # and the density varies
    ds.set_epoch(0)
    again = MVSDataset(root, guidance="fmvg", num_views=3, stride=16, seed=5, hint_augment=HintAugment(**augment))
    torch.testing.assert_close(_all_hints(again, 2), _all_hints(ds, 0), rtol=0, atol=0)


def test_hint_augment_draw_ranges():
    spec = HintAugment(density=(0.01, 0.1), empty=0.25, noise=(0.01, 0.03), outliers=(0.0, 0.05))
    rng = np.random.default_rng(0)
    draws = np.array([spec.draw(rng)[:3] for _ in range(4000)])
    kept = draws[draws[:, 0] > 0]
    assert abs(1 - len(kept) / len(draws) - 0.25) < 0.03
    assert kept[:, 0].min() >= 0.01 and kept[:, 0].max() <= 0.1
    assert abs(np.median(np.log(kept[:, 0])) - np.log(np.sqrt(0.01 * 0.1))) < 0.1  # log-uniform
    assert draws[:, 1].min() >= 0.01 and draws[:, 1].max() <= 0.03
    assert draws[:, 2].min() >= 0 and draws[:, 2].max() <= 0.05


def test_hint_augment_draws_patterns(root):
    """A pattern drawn per sample, every listed one seen; the sample's hints are that pattern's."""
    spec = HintAugment(density=(0.05, 0.05), patterns=["uniform", "lines"])
    rng = np.random.default_rng(0)
    patterns = [spec.draw(rng)[3] for _ in range(200)]
    assert set(patterns) == {"uniform", "lines"} and 60 < patterns.count("lines") < 140
    ds = MVSDataset(root, guidance="g", num_views=3, stride=16, seed=5, hint_augment=spec)
    for index in range(len(ds)):
        rng = np.random.default_rng(hint_core.derive_seed(5, 0, index, HINT_AUGMENT_STREAM))
        density, _, _, pattern = spec.draw(rng)
        hints = ds[index]["hints"][0].numpy()
        rows = np.flatnonzero(hints.any(axis=1))
        if pattern == "lines":  # scan lines sqrt(8 / density) rows apart
            assert len(rows) and np.all(np.diff(rows) >= int(np.sqrt(8 / density)) - 1)
        else:
            assert len(rows) > hints.shape[0] // 2
    with pytest.raises(ValueError, match="hint_augment.patterns"):
        HintAugment(patterns=["spiral"])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"hint_augment": {"density": (0.0, 0.1)}}, "hint_augment.density"),
        ({"hint_augment": {"density": (0.2, 0.1)}}, "hint_augment.density"),
        ({"hint_augment": {"density": 0.1}}, "hint_augment.density"),
        ({"hint_augment": {"empty": 1.5}}, "hint_augment.empty"),
        ({"hint_augment": {"noise": (-1, 0)}}, "hint_augment.noise"),
        ({"hint_augment": {"dropout": 0.1}}, "unknown keys"),
        ({"hint_augment": 0.1}, "hint_augment: expected a mapping"),
        ({"hint_compat": "authors"}, "hint_compat"),
    ],
)
def test_bad_hint_options(root, kwargs, message):
    with pytest.raises(ValueError, match=message):
        MVSDataset(root, guidance="fmvg", num_views=3, stride=16, **kwargs)


def test_fmvg_in_two_workers_is_deterministic(root):
    ds = MVSDataset(root, guidance="fmvg", density=0.1, num_views=3, stride=16, seed=1)
    assert len(ds) == 12
    in_workers = _all_hints(ds, 2)
    assert torch.equal(in_workers, _all_hints(ds, 2))  # across runs
    assert torch.equal(in_workers, _all_hints(ds, 0))  # across worker counts (and the main process)
    assert all(int((h > 0).sum()) > 50 for h in in_workers)
    mvg = _all_hints(MVSDataset(root, guidance="mvg", density=0.1, num_views=3, stride=16, seed=1), 2)
    kept = in_workers > 0
    assert torch.equal(in_workers[kept], mvg[kept])  # the filter only removes hints
    assert int(kept.sum()) < int((mvg > 0).sum())
    ds.set_epoch(1)
    epoch1 = _all_hints(ds, 2)
    assert not torch.equal(epoch1, in_workers)
    np.testing.assert_array_equal(epoch1[5, 0].numpy(), _expected(root, ds, 5, "fmvg", epoch=1))


def test_fixed_hints_ignore_the_epoch(root):
    ds = MVSDataset(root, guidance="mvg", density=0.05, num_views=3, stride=16, fixed_hints=True)
    first = _all_hints(ds, 2)
    ds.set_epoch(3)
    assert torch.equal(first, _all_hints(ds, 2))
    test = MVSDataset(root, split="test", guidance="mvg", density=0.05, num_views=3, stride=16)
    assert test.fixed_hints
    other_seed = MVSDataset(root, guidance="mvg", density=0.05, num_views=3, stride=16, fixed_hints=True, seed=9)
    assert not torch.equal(first, _all_hints(other_seed, 0))


def test_hint_options_pass_through(root):
    base = {"guidance": "g", "density": 0.2, "num_views": 2, "stride": 16}
    grid = MVSDataset(root, hint_pattern="grid", **base)[0]["hints"][0].numpy()
    np.testing.assert_array_equal(grid, hint_core.sample_hints(
        io.read_pfm(root / "scene_000" / "depths" / "00000000.pfm")[None], 0.2, seed=hint_core.derive_seed(0, 0, 0), pattern="grid")[0])  # fmt: skip
    clean = MVSDataset(root, **base)[0]["hints"][0]
    noisy = MVSDataset(root, hint_noise=0.05, **base)[0]["hints"][0]
    on = clean > 0
    assert torch.equal(on, noisy > 0)
    ratio = (noisy[on] / clean[on] - 1).abs().median().item()
    assert 0.01 < ratio < 0.1  # relative Gaussian noise of std 5 %
    outliers = MVSDataset(root, hint_outliers=0.3, **base)[0]["hints"][0]
    changed = (outliers[on] - clean[on]).abs() > 1e-6
    assert 0.15 < changed.float().mean().item() < 0.45


def test_real_hololens_fmvg_in_workers(shared_data):
    ds = RGBDSequenceDataset(
        shared_data("dvmvs-hololens"), poses="world_from_cam", guidance="fmvg", density=0.03, num_views=4,
        keyframes="keyframes/keyframe+hololens-dataset+000+nmeas+3", height=192, width=256,
    )  # fmt: skip
    subset = Subset(ds, [0, 30, 60, 90])
    batches = list(DataLoader(subset, batch_size=2, num_workers=2))
    hints = torch.cat([b["hints"][:, 0] for b in batches])
    depth = torch.cat([b["depth"] for b in batches])
    assert torch.equal(hints, torch.stack([ds[i]["hints"][0] for i in (0, 30, 60, 90)]))
    on = (hints > 0) & (depth > 0)
    rel = ((hints[on] - depth[on]).abs() / depth[on]).numpy()
    assert (hints > 0).float().mean() > 0.02  # more than the reference view alone gives
    assert np.mean(rel < 0.02) > 0.9  # filtered multi-view hints agree with the reference sensor depth
