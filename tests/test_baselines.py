"""No-network baselines (mvg.baselines): known answers on a plane, the network call interface,
``mvg eval --baseline`` / ``mvg reconstruct --baseline`` end to end, the non-hint metric by hand,
and the command-line errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from mvg.baselines import BASELINES, build_baseline
from mvg.fills import BILATERAL_MVS, bilateral_batch_fill, interpolate_hints, plane_fill_map
from mvg.hints import bilateral_fill
from bilateral_reference import box_mean, fill_reference
from mvg.cli import main
from test_train import TINY_OPTIONS, VIEWS, make_tiny_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HEIGHT, WIDTH = 24, 32


def _plane(height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """``[H,W]`` depth of a plane, 2 .. 2.9 over the image (float64)."""
    v, u = np.mgrid[0:height, 0:width]
    return 2.0 + 0.02 * u + 0.01 * v


def _plane_hints() -> tuple[np.ndarray, np.ndarray]:
    """The plane's hints at the four corners of rows 4..19 x columns 5..26 (so their hull is that
    rectangle) plus 25 random pixels inside it; ``(hints [H,W] float32, hull mask [H,W] bool)``."""
    depth = _plane()
    rng = np.random.default_rng(7)
    rows = np.concatenate([[4, 4, 19, 19], rng.integers(5, 19, 25)])
    cols = np.concatenate([[5, 26, 5, 26], rng.integers(6, 26, 25)])
    hints = np.zeros((HEIGHT, WIDTH), np.float32)
    hints[rows, cols] = depth[rows, cols]
    hull = np.zeros((HEIGHT, WIDTH), bool)
    hull[4:20, 5:27] = True
    return hints, hull


def test_interpolation_reproduces_a_plane_inside_the_hull_and_the_nearest_hint_outside() -> None:
    hints, hull = _plane_hints()
    dense = interpolate_hints(hints)
    assert dense.shape == hints.shape and dense.dtype == np.float32
    np.testing.assert_allclose(dense[hull], _plane()[hull], atol=1e-5)  # float32 hints, exact plane
    # outside the hull: the value of a hint at the smallest distance (ties: any of them)
    hv, hu = np.nonzero(hints)
    ov, ou = np.nonzero(~hull)
    dist2 = (ov[:, None] - hv) ** 2 + (ou[:, None] - hu) ** 2  # [outside pixels, hints]
    is_nearest = dist2 == dist2.min(axis=1, keepdims=True)
    assert np.all(np.any(is_nearest & (dense[ov, ou][:, None] == hints[hv, hu]), axis=1))
    assert np.array_equal(dense[hints > 0], hints[hints > 0])


def test_interpolation_degenerate_hints() -> None:
    empty = np.zeros((6, 7), np.float32)
    assert np.array_equal(interpolate_hints(empty), empty)
    two = empty.copy()
    two[1, 1], two[4, 5] = 2.0, 4.0
    assert np.array_equal(interpolate_hints(two), np.full_like(empty, 3.0))  # their mean
    line = empty.copy()
    line[3, 0], line[3, 3], line[3, 6] = 1.0, 2.0, 5.0  # collinear: no triangle, nearest everywhere
    expected = np.repeat(np.array([[1, 1, 2, 2, 2, 5, 5]], np.float32), 6, axis=0)
    assert np.array_equal(interpolate_hints(line), expected)
    with pytest.raises(ValueError, match=r"hints: expected an \[H, W\] map"):
        interpolate_hints(np.zeros((1, 6, 7), np.float32))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_baselines_have_the_call_interface_of_a_network(dtype) -> None:
    """``baseline(batch)`` on a collated batch: a sample with the plane's hints and one without."""
    from mvg.fills import plane_fill

    hints, hull = _plane_hints()
    batch = {"hints": torch.from_numpy(np.stack([hints, np.zeros_like(hints)]))[:, None].to(dtype)}
    image = np.random.default_rng(3).random((3, HEIGHT, WIDTH))
    batch["images"] = torch.from_numpy(image)[None, None].expand(2, VIEWS, 3, HEIGHT, WIDTH).to(dtype)
    fills = {"interpolation": interpolate_hints, "prior": plane_fill_map,
             "bilateral": lambda h: bilateral_fill(h, image.astype(np.float32))}  # fmt: skip
    for name in BASELINES:
        baseline = build_baseline(name).eval()
        assert baseline.name == name and baseline.guided and not list(baseline.parameters())
        out = baseline(batch)
        assert out["depth"].shape == out["confidence"].shape == (2, HEIGHT, WIDTH), name
        assert out["depth"].dtype == out["confidence"].dtype == dtype, name
        assert out["stage_depths"]["1"] is out["depth"]
        assert torch.equal(out["confidence"], torch.tensor([1.0, 0.0], dtype=dtype)[:, None, None].expand(2, HEIGHT, WIDTH))
        assert not out["depth"][1].any(), name  # no hints: no depth
        np.testing.assert_allclose(out["depth"][0].numpy(), fills[name](hints), rtol=1e-6, err_msg=name)
    prior = build_baseline("prior")(batch)["depth"]
    assert torch.equal(prior.float(), plane_fill(batch["hints"].float())[0][:, 0])  # the GuideNet prior, reused
    # the prior of a plane: close on average (a window without three hints falls back to push-pull)
    assert float((prior[0] - torch.from_numpy(_plane()).to(dtype))[torch.from_numpy(hull)].abs().mean()) < 0.01


def test_baseline_errors() -> None:
    with pytest.raises(ValueError, match=r"baseline: expected one of \['bilateral', 'interpolation', 'prior'\], got 'cubic'"):
        build_baseline("cubic")
    with pytest.raises(ValueError, match=r"batch\['images'\]: the bilateral baseline needs the \[B, V, 3, H, W\] images"):
        build_baseline("bilateral")({"hints": torch.ones(1, 1, 4, 4)})
    baseline = build_baseline("interpolation")
    with pytest.raises(ValueError, match=r"needs batch\['hints'\]"):
        baseline({"images": torch.zeros(1, 2, 3, 4, 4)})
    with pytest.raises(ValueError, match=r"batch\['hints'\]: expected a floating-point \[B, 1, H, W\]"):
        baseline({"hints": torch.zeros(1, 4, 4)})


def test_nonhint_relative_error_by_hand() -> None:
    """``err_rel_0.02_nonhint``: the fraction of valid-GT pixels without a hint whose relative error
    exceeds 2 %, per image, averaged over images."""
    from mvg.evaluate import DepthMetrics, depth_metrics

    gt = np.array([[1.0, 2.0, 4.0], [1.0, 0.0, 2.0]], np.float32)  # (1, 1) invalid
    pred = np.array([[1.03, 2.01, 4.5], [1.0, 9.0, 1.9]], np.float32)  # rel errors .03 .005 .125 / 0 - .05
    hints = np.array([[1.0, 0.0, 4.0], [0.0, 3.0, 0.0]], np.float32)  # hints at (0,0), (0,2), (1,1)
    metrics = depth_metrics(pred, gt, hints)
    # all valid: 5 pixels, 3 above 2 % (.03, .125, .05); non-hint valid: (0,1) .005, (1,0) 0, (1,2) .05
    assert metrics["err_rel_0.02"] == pytest.approx(3 / 5)
    assert metrics["err_rel_0.02_nonhint"] == pytest.approx(1 / 3)
    assert metrics["mae_nonhint"] == pytest.approx((0.01 + 0.0 + 0.1) / 3, rel=1e-5)
    acc = DepthMetrics()
    acc.update(pred, gt, hints)
    acc.update(gt, gt, hints)  # a perfect second image
    assert acc.compute()["err_rel_0.02_nonhint"] == pytest.approx((1 / 3 + 0) / 2)


# --- the command line ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A tiny synthetic scene (``mvg synth`` size of tests/test_cli.py) and an untrained tiny guided
    MVSNet checkpoint (for the keys of a checkpoint's metrics)."""
    from mvg.checkpoint import save_checkpoint
    from mvg.models import build_model

    root = tmp_path_factory.mktemp("baselines")
    scene = make_tiny_scene(root / "scene")
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.pt", build_model("mvsnet", guided=True, **TINY_OPTIONS))
    return {"root": root, "scene": scene, "ckpt": ckpt}


HINTS = ["--guidance", "fmvg", "--density", "0.05", "--views", str(VIEWS), "--seed", "3", "--device", "cpu"]


def test_eval_baseline_metrics_and_keys_match_a_checkpoint_run(workspace, tmp_path, capsys) -> None:
    from mvg.data.io import read_pfm
    from mvg.evaluate import data_config_for_baseline
    from mvg.data.datasets import build_dataset

    scene = workspace["scene"]
    runs = {}
    for name, source in {"ckpt": ["--ckpt", str(workspace["ckpt"])], "interpolation": ["--baseline", "interpolation"]}.items():
        out = tmp_path / f"{name}.json"
        assert main(["eval", *source, "--data", str(scene), *HINTS, "--json", str(out), "--save", str(tmp_path / name)]) == 0
        runs[name] = (json.loads(out.read_text()), capsys.readouterr().out)
    (ckpt_metrics, ckpt_table), (metrics, table) = runs["ckpt"], runs["interpolation"]
    assert set(metrics) == set(ckpt_metrics) and "err_rel_0.02_nonhint" in metrics
    assert table.splitlines()[0] == "interpolation (baseline, no network), hints fmvg at density 0.05"
    assert [line.split()[0] for line in table.splitlines()[1:]] == [line.split()[0] for line in ckpt_table.splitlines()[1:]]
    assert metrics["images"] == VIEWS
    # the same hints as the dataset gives, interpolated; the metrics by hand from the saved maps
    data = data_config_for_baseline("interpolation", scene, guidance="fmvg", density=0.05, num_views=VIEWS, seed=3)
    dataset = build_dataset(data)
    rel, rel_nonhint = [], []
    for index in range(len(dataset)):
        sample = dataset[index]
        hints = sample["hints"][0].numpy()
        view_id = int(sample["view_ids"][0])
        pred = read_pfm(tmp_path / "interpolation" / scene.name / "depth_est" / f"{view_id:08d}.pfm")
        np.testing.assert_array_equal(pred, interpolate_hints(hints))
        gt = read_pfm(scene / "depths" / f"{view_id:08d}.pfm")
        valid, nonhint = gt > 0, (gt > 0) & ~(hints > 0)
        assert valid.sum() > nonhint.sum() > 0
        rel.append(np.mean(np.abs(pred - gt)[valid] / gt[valid] > 0.02))
        rel_nonhint.append(np.mean(np.abs(pred - gt)[nonhint] / gt[nonhint] > 0.02))
    assert metrics["err_rel_0.02"] == pytest.approx(np.mean(rel), rel=1e-6)
    assert metrics["err_rel_0.02_nonhint"] == pytest.approx(np.mean(rel_nonhint), rel=1e-6)
    assert 0 < metrics["err_rel_0.02"] < metrics["err_rel_0.02_nonhint"] < 1  # hints themselves are exact


@pytest.mark.parametrize("name", ["prior", "bilateral"])
def test_reconstruct_with_a_baseline(workspace, tmp_path, name: str) -> None:
    from mvg.data.io import read_pfm
    from mvg.fusion import read_ply

    scene, out = workspace["scene"], tmp_path / "rec"
    args = ["reconstruct", "--scene", str(scene), "--baseline", name, *HINTS, "--out", str(out)]
    assert main([*args, "--min-views", "1", "--json", str(tmp_path / "rec.json")]) == 0
    saved = tmp_path / "eval"
    assert main(["eval", "--baseline", name, "--data", str(scene), *HINTS, "--save", str(saved)]) == 0
    for view_id in range(VIEWS):  # the depth maps of eval, confidence 1
        depth = read_pfm(out / "depth_est" / f"{view_id:08d}.pfm")
        np.testing.assert_array_equal(depth, read_pfm(saved / scene.name / "depth_est" / f"{view_id:08d}.pfm"))
        assert np.all(read_pfm(out / "confidence" / f"{view_id:08d}.pfm") == 1.0)
    points, _ = read_ply(out / "fused.ply")
    result = json.loads((tmp_path / "rec.json").read_text())
    assert result["points"] == len(points) > 0 and result["views"] == VIEWS
    assert 0 < result["depth"]["err_rel_0.02_nonhint"] < 1


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("both", r"--ckpt/--baseline: give a checkpoint or a baseline, not both"),
        ("neither", r"--ckpt: expected a checkpoint .* \(or --baseline NAME"),
        ("unknown", r"--baseline: expected one of \['bilateral', 'interpolation', 'prior'\], got 'cubic'"),
        ("guidance_none", r"guidance: the interpolation baseline fills hints, so it needs a hint mode .* got 'none'"),
        ("guidance_missing", r"guidance: .* got nothing \(there is no checkpoint to inherit it from\)"),
        ("density_missing", r"density: the prior baseline needs the hint density \(--density"),
        ("reconstruct_both", r"--ckpt/--baseline: give a checkpoint or a baseline, not both"),
        ("reconstruct_guidance", r"guidance: the prior baseline fills hints"),
        ("density_zero", r"density: the bilateral baseline fills the hints, and at density 0 there are none: every pixel would be unknown"),
        ("reconstruct_density_zero", r"density: the interpolation baseline fills the hints, and at density 0 there are none"),
    ],
)
def test_bad_baseline_arguments_are_one_clear_line(case, message, workspace, tmp_path, capsys) -> None:
    scene, ckpt = str(workspace["scene"]), str(workspace["ckpt"])
    data = ["--data", scene, "--device", "cpu"]
    out = str(tmp_path / "rec")
    argv = {
        "both": ["eval", "--ckpt", ckpt, "--baseline", "interpolation", *data, "--guidance", "fmvg", "--density", "0.05"],
        "neither": ["eval", *data],
        "unknown": ["eval", "--baseline", "cubic", *data, "--guidance", "fmvg", "--density", "0.05"],
        "guidance_none": ["eval", "--baseline", "interpolation", *data, "--guidance", "none", "--density", "0.05"],
        "guidance_missing": ["eval", "--baseline", "interpolation", *data, "--density", "0.05"],
        "density_missing": ["eval", "--baseline", "prior", *data, "--guidance", "g"],
        "reconstruct_both": ["reconstruct", "--scene", scene, "--ckpt", ckpt, "--baseline", "prior", "--guidance", "g", "--out", out],
        "reconstruct_guidance": ["reconstruct", "--scene", scene, "--baseline", "prior", "--density", "0.05", "--out", out],
        "density_zero": ["eval", "--baseline", "bilateral", *data, "--guidance", "fmvg", "--density", "0"],
        "reconstruct_density_zero": [
            "reconstruct", "--scene", scene, "--baseline", "interpolation", "--guidance", "g", "--density", "0", "--out", out,
        ],  # fmt: skip
    }[case]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line and not re.match(r"^[DIWE] mvg[\w.]*: ", line)]
    assert len(lines) == 1 and lines[0].startswith(f"mvg {argv[0]}: error: "), lines
    assert re.search(message, lines[0]), lines[0]


def test_the_help_names_every_baseline() -> None:
    from mvg.cli import build_parser

    parser = build_parser()
    for command in ("eval", "reconstruct"):
        sub = parser._subparsers._group_actions[0].choices[command]  # noqa: SLF001
        text = sub.format_help()
        assert all(f"'{name}'" in " ".join(text.split()) for name in BASELINES), command


def test_experiments_table2_uses_the_package_fills() -> None:
    import sys

    experiments = str(Path(__file__).resolve().parents[1] / "experiments")
    loaded = {name for name in ("runner", "table2") if name in sys.modules}
    sys.path.insert(0, experiments)
    try:
        import table2

        assert table2.FILLS == {"interp": interpolate_hints, "prior": plane_fill_map}
    finally:
        sys.path.remove(experiments)
        for name in {"runner", "table2"} - loaded:  # as test_table2 expects to find them
            sys.modules.pop(name, None)


# --- the bilateral fill -------------------------------------------------------------------------


def _box_by_hand(image: np.ndarray, window: int) -> np.ndarray:
    """The mean of the image's pixels in the window around each pixel, those inside the image."""
    r, (_, height, width) = window // 2, image.shape
    out = np.empty(image.shape)
    for y in range(height):
        for x in range(width):
            out[:, y, x] = image[:, max(y - r, 0) : y + r + 1, max(x - r, 0) : x + r + 1].mean(axis=(1, 2))
    return out


def _bilateral_by_hand(
    hints: np.ndarray, image: np.ndarray, spatial: float, color: float, ridge: float,
    guide: np.ndarray | None = None, guide_sigma: float = 1.0,
) -> np.ndarray:  # fmt: skip
    """The fill of one pixel at a time from every hint (``neighbors`` = all of them): weighted
    least squares of ``depth = a + b (u_q - u_p) / s + c (v_q - v_p) / s`` with the slope
    penalty ``ridge (b^2 + c^2)`` (weights normalised to sum 1), clamped to the hints' range;
    with a ``guide``, each weight also times the Gaussian of the log-guide gap where both are > 0."""
    height, width = hints.shape
    v, u = np.nonzero(hints > 0)
    s = np.sqrt(height * width / len(v))
    out = np.empty((height, width))
    for pv in range(height):
        for pu in range(width):
            d2 = (v - pv) ** 2 + (u - pu) ** 2
            c2 = ((image[:, v, u] - image[:, pv, pu][:, None]) ** 2).sum(0)
            w = np.exp(-0.5 * d2 / (spatial * s) ** 2 - 0.5 * c2 / color**2)
            if guide is not None:
                for i in range(len(v)):
                    if guide[v[i], u[i]] > 0 and guide[pv, pu] > 0:
                        w[i] *= np.exp(-0.5 * (np.log(guide[v[i], u[i]] / guide[pv, pu]) / guide_sigma) ** 2)
            w = w + 1e-12
            w = w / w.sum()
            a = np.stack([np.ones(len(v)), (u - pu) / s, (v - pv) / s], 1)
            lhs = (a * w[:, None]).T @ a + ridge * np.diag([0.0, 1.0, 1.0])
            out[pv, pu] = np.linalg.solve(lhs, (a * w[:, None]).T @ hints[v, u])[0]
    out = np.clip(out, hints[v, u].min(), hints[v, u].max())
    return np.where(hints > 0, hints, out)


def test_bilateral_fill_matches_a_pixel_by_pixel_reference() -> None:
    rng = np.random.default_rng(0)
    height, width = 9, 11
    hints = np.zeros((height, width), np.float32)
    rows, cols = rng.integers(0, height, 10), rng.integers(0, width, 10)
    hints[rows, cols] = rng.uniform(1.0, 3.0, 10)
    image = rng.random((3, height, width)).astype(np.float32)
    n = int((hints > 0).sum())
    got = bilateral_fill(hints, image, neighbors=n, spatial=0.5, color=0.3, ridge=0.05)
    np.testing.assert_allclose(got, _bilateral_by_hand(hints, image, 0.5, 0.3, 0.05), rtol=2e-6)


def test_bilateral_fill_with_a_guide_and_a_colour_window_matches_the_reference() -> None:
    rng = np.random.default_rng(1)
    height, width = 8, 10
    hints = np.zeros((height, width), np.float32)
    hints[rng.integers(0, height, 9), rng.integers(0, width, 9)] = rng.uniform(1.0, 3.0, 9)
    image = rng.random((3, height, width)).astype(np.float32)
    guide = rng.uniform(0.5, 4.0, (height, width)).astype(np.float32)
    guide[2, :4] = 0.0  # no guide depth there: those pairs keep their weight
    guide[5, 5] = np.nan
    n = int((hints > 0).sum())
    got = bilateral_fill(hints, image, neighbors=n, spatial=0.6, color=0.4, ridge=0.02, color_window=3,
                         guide=guide, guide_sigma=0.3)  # fmt: skip
    want = _bilateral_by_hand(hints, _box_by_hand(image.astype(np.float64), 3), 0.6, 0.4, 0.02, np.nan_to_num(guide), 0.3)
    np.testing.assert_allclose(got, want, rtol=2e-6)
    np.testing.assert_allclose(box_mean(image, 5), _box_by_hand(image.astype(np.float64), 5), rtol=1e-12)


def test_bilateral_fill_takes_the_nearest_hints_ties_by_row_major_order() -> None:
    """Hints on a regular grid put many at the same distance from a pixel: the core keeps the
    ones first in row-major order, as the numpy + scipy reference does; a batch and 1 or 2
    threads give the same maps."""
    rng = np.random.default_rng(2)
    height, width = 40, 52
    hints = np.zeros((height, width), np.float32)
    hints[2::5, 3::5] = rng.uniform(1.0, 4.0, hints[2::5, 3::5].shape)
    hints[rng.integers(0, height, 30), rng.integers(0, width, 30)] = rng.uniform(1.0, 4.0, 30)
    image = rng.random((3, height, width)).astype(np.float32)
    guide = rng.uniform(1.0, 4.0, (height, width)).astype(np.float32)
    # Without a ridge a 5-hint plane fit can be ill-conditioned, where two solvers part in the 6th digit.
    cases = (({}, 1e-6), ({"guide": guide, **BILATERAL_MVS}, 1e-6), ({"neighbors": 5, "ridge": 0.0, "spatial": 0.8}, 1e-4))
    for options, rtol in cases:
        want = fill_reference(hints, image, **options)
        np.testing.assert_allclose(bilateral_fill(hints, image, num_threads=1, **options), want, rtol=rtol)
    batch = torch.from_numpy(np.stack([hints, np.roll(hints, 7, axis=1)]))
    pictures = torch.from_numpy(np.stack([image, image[::-1].copy()]))
    got = bilateral_fill(batch, pictures, num_threads=2)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float32 and got.shape == (2, height, width)
    for b in range(2):
        np.testing.assert_array_equal(got[b].numpy(), bilateral_fill(batch[b].numpy(), pictures[b].numpy(), num_threads=1))


def test_bilateral_fill_follows_the_depth_edges_of_its_guide() -> None:
    """Two walls of the same colour: only the guide (here the true depth off by a factor 1.3, as a
    network wrong in scale) tells them apart, and with it the fill keeps them apart."""
    depth = np.where(np.arange(WIDTH) < 16, 1.0, 2.0)[None].repeat(HEIGHT, 0).astype(np.float32)
    grey = np.full((3, HEIGHT, WIDTH), 0.5, np.float32)
    hints = np.zeros_like(depth)
    hints[1::4, 1::4] = depth[1::4, 1::4]
    guided = bilateral_fill(hints, grey, guide=1.3 * depth, guide_sigma=0.07)
    np.testing.assert_allclose(guided, depth, rtol=1e-6)
    assert np.abs(bilateral_fill(hints, grey) - depth).max() > 0.2  # colour alone mixes the walls
    np.testing.assert_array_equal(bilateral_fill(hints, grey, guide=np.zeros_like(depth)), bilateral_fill(hints, grey))


def test_bilateral_fill_is_exact_on_a_plane_and_keeps_a_depth_step_at_a_colour_edge() -> None:
    hints, hull = _plane_hints()
    flat = np.full((3, HEIGHT, WIDTH), 0.5, np.float32)
    np.testing.assert_allclose(bilateral_fill(hints, flat, ridge=0.0)[hull], _plane()[hull], rtol=1e-5)
    # two walls, 1 and 2 units away, meeting at column 16, one dark and one bright; hints every 4 px
    depth = np.where(np.arange(WIDTH) < 16, 1.0, 2.0)[None].repeat(HEIGHT, 0).astype(np.float32)
    image = np.where(depth == 1.0, 0.1, 0.9)[None].repeat(3, 0).astype(np.float32)
    hints = np.zeros_like(depth)
    hints[1::4, 1::4] = depth[1::4, 1::4]
    fill = bilateral_fill(hints, image)
    np.testing.assert_allclose(fill, depth, rtol=1e-6)  # no pixel mixes the walls
    assert np.abs(interpolate_hints(hints) - depth).max() > 0.2  # which a colour-blind fill does
    np.testing.assert_array_equal(bilateral_fill(np.zeros_like(depth), image), np.zeros_like(depth))
    one = np.zeros_like(depth)
    one[3, 3] = 1.5
    np.testing.assert_array_equal(bilateral_fill(one, image), np.full_like(depth, 1.5))


def test_bilateral_fill_reads_integer_images_by_their_range() -> None:
    """A uint8 image is 0-255 and a uint16 one 0-65535: each gives the fill of the same image in
    [0, 1] (uint8 read as 0-255 colours gave depth off by 0.75 on hints of 1 to 2)."""
    rng = np.random.default_rng(9)
    colours = rng.integers(0, 256, (3, 24, 32)).astype(np.uint8)
    hints = np.zeros((24, 32), np.float32)
    hints.flat[rng.choice(24 * 32, 40, replace=False)] = 1.0 + rng.random(40).astype(np.float32)
    expected = bilateral_fill(hints, colours.astype(np.float32) / np.float32(255))
    np.testing.assert_array_equal(bilateral_fill(hints, colours), expected)
    np.testing.assert_array_equal(bilateral_fill(hints, colours.astype(np.uint16) * 257), expected)
    np.testing.assert_array_equal(bilateral_fill(torch.from_numpy(hints), torch.from_numpy(colours)).numpy(), expected)


def test_bilateral_fill_errors_name_the_argument() -> None:
    hints, image = np.ones((4, 5), np.float32), np.zeros((3, 4, 5), np.float32)
    with pytest.raises(ValueError, match=r"image: expected \[3, 4, 5\]"):
        bilateral_fill(hints, image[:, :3])
    with pytest.raises(ValueError, match=r"hints: expected a non-empty \[H, W\] or \[B, H, W\] map"):
        bilateral_fill(hints[None, None], image)
    with pytest.raises(ValueError, match=r"image: expected \[1, 3, 4, 5\]"):
        bilateral_fill(hints[None], image)
    for name, value in (("neighbors", 0), ("spatial", 0.0), ("color", -1.0), ("ridge", -0.1), ("num_threads", 0),
                        ("color_window", 4), ("guide_sigma", 0.0), ("spatial", float("nan"))):  # fmt: skip
        with pytest.raises(ValueError, match=f"{name}: expected"):
            bilateral_fill(hints, image, **{name: value})
    for name, value in (("neighbors", 2**70), ("neighbors", 2**32), ("color_window", 2**64 + 1)):
        with pytest.raises(ValueError, match=f"{name}: expected an (odd )?integer >= 1 \\(at most 4294967295\\), got {value}"):
            bilateral_fill(hints, image, **{name: value})
    for dtype in (np.int32, np.int8, np.uint32, np.int64):
        with pytest.raises(TypeError, match=f"image: expected uint8 \\(0-255\\), uint16 \\(0-65535\\) or floating-point \\(0-1\\) images, got dtype {np.dtype(dtype)}"):
            bilateral_fill(hints, image.astype(dtype))
    stained = image.copy()
    stained[2, 1, 3] = np.inf
    with pytest.raises(ValueError, match=r"image: expected finite colours, got inf at sample 0, channel 2, row 1, column 3"):
        bilateral_fill(hints, stained)
    with pytest.raises(ValueError, match=r"guide: expected a depth map shaped like the hints \[4, 5\]"):
        bilateral_fill(hints, image, guide=hints[:3])
    with pytest.raises(ValueError, match=r"guide: expected \[1, 4, 5\] depth"):
        bilateral_batch_fill(torch.ones(1, 1, 4, 5), torch.zeros(1, 3, 4, 5), guide=torch.ones(1, 1, 4, 5))
