"""The ``mvg`` command line end to end on a tiny synthetic scene, and its handling of bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from mvg.cli import main
from test_train import HEIGHT, TINY_OPTIONS, VIEWS, WIDTH, make_tiny_scene

LOG_LINE = re.compile(r"^[DIWE] mvg[\w.]*: ")

SPEC_KEYS = {
    *(f"{name}{suffix}" for suffix in ("", "_nonhint") for name in (
        "err_abs_1", "err_abs_2", "err_abs_3", "err_abs_4", "err_rel_0.01", "err_rel_0.02", "err_rel_0.05", "mae",
    )),
    "images",
}  # fmt: skip
#: ``mvg eval --json`` adds the confidence halves (mvg.evaluate.CONFIDENCE_HALVES).
EVAL_KEYS = SPEC_KEYS | {"err_rel_0.02_confident", "err_rel_0.02_unconfident"}


def _train_args(scene: Path, out: Path, config: Path, *extra: str) -> list[str]:
    return [
        "train", "--config", str(config), "--data", str(scene), "--views", str(VIEWS), "--density", "0.05",
        "--checkpoint-every", "1", "--log-every", "1", "--device", "cpu", "--out", str(out), *extra,
    ]  # fmt: skip


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A scene, a model YAML, and a guided run trained for 2 steps through the CLI."""
    root = tmp_path_factory.mktemp("cli")
    scene = make_tiny_scene(root / "scene")
    config = root / "tiny.yaml"
    config.write_text("model:\n  name: mvsnet\n  options: " + json.dumps(TINY_OPTIONS) + "\n")
    run = root / "run"
    assert main(_train_args(scene, run, config, "--guidance", "fmvg", "--iters", "2")) == 0
    return {"root": root, "scene": scene, "config": config, "run": run, "ckpt": run / "last.pt"}


def test_train_writes_checkpoint_log_and_config(workspace):
    from mvg.checkpoint import load_checkpoint
    from mvg.config import load_config
    from mvg.train import read_metrics

    ckpt = load_checkpoint(workspace["ckpt"])
    assert ckpt["step"] == 2 and ckpt["model"]["name"] == "mvsnet" and ckpt["model"]["guided"]
    assert ckpt["model"]["config"]["feature_base_channels"] == TINY_OPTIONS["feature_base_channels"]
    cfg = load_config(workspace["run"] / "config.yaml")
    assert cfg.data.guidance == "fmvg" and cfg.data.density == 0.05 and cfg.model.options == TINY_OPTIONS
    assert [r["step"] for r in read_metrics(workspace["run"] / "metrics.csv")] == [1, 2]


def test_resume_from_the_command_line(workspace, tmp_path):
    import shutil

    from mvg.checkpoint import load_checkpoint
    from mvg.train import read_metrics

    run = tmp_path / "run"
    shutil.copytree(workspace["run"], run)
    # the run's config comes from the checkpoint: only the new length is given
    assert main(["train", "--resume", str(run / "last.pt"), "--iters", "3", "--out", str(run)]) == 0
    assert load_checkpoint(run / "last.pt")["step"] == 3
    assert [r["step"] for r in read_metrics(run / "metrics.csv")] == [1, 2, 3]
    assert main(["train", "--resume", "--out", str(run), "--iters", "3"]) == 0  # already done: no step
    assert load_checkpoint(run / "last.pt")["step"] == 3


def test_eval_json_matches_an_independent_computation(workspace, tmp_path, capsys):
    from mvg.data.io import read_pfm

    out_json, saved = tmp_path / "m.json", tmp_path / "pred"
    args = ["eval", "--ckpt", str(workspace["ckpt"]), "--data", str(workspace["scene"]), "--json", str(out_json)]
    assert main([*args, "--save", str(saved), "--device", "cpu"]) == 0
    table = capsys.readouterr().out
    assert "err_abs_1" in table and "non-hint" in table
    metrics = json.loads(out_json.read_text())
    assert set(metrics) == EVAL_KEYS
    assert metrics["images"] == VIEWS
    scene = workspace["scene"]
    per_image = {"err_abs_1": [], "err_rel_0.05": [], "mae": []}
    for vid in range(VIEWS):
        pred = read_pfm(saved / scene.name / "depth_est" / f"{vid:08d}.pfm")
        gt = read_pfm(scene / "depths" / f"{vid:08d}.pfm")
        assert pred.shape == gt.shape == (HEIGHT, WIDTH)
        err = np.abs(pred - gt)[gt > 0]
        per_image["err_abs_1"].append(np.mean(err > 1))
        per_image["err_rel_0.05"].append(np.mean(err / gt[gt > 0] > 0.05))
        per_image["mae"].append(err.mean())
    for key, values in per_image.items():
        assert metrics[key] == pytest.approx(np.mean(values), rel=1e-5, abs=1e-7), key
    assert all(0 <= metrics[k] <= 1 for k in EVAL_KEYS if k.startswith("err_"))


def test_reconstruct_writes_depths_and_the_fused_cloud(workspace, tmp_path):
    from mvg.data.io import read_cam_file, read_image, read_pfm
    from mvg.fusion import FusionConfig, ViewDepth, fuse_depth_maps, pairs_from_file, read_ply

    out = tmp_path / "rec"
    scene = workspace["scene"]
    args = ["reconstruct", "--scene", str(scene), "--ckpt", str(workspace["ckpt"]), "--out", str(out)]
    metrics_path = tmp_path / "rec.json"
    assert main([*args, "--min-confidence", "0", "--min-views", "1", "--device", "cpu", "--json", str(metrics_path)]) == 0
    points, colors = read_ply(out / "fused.ply")
    assert len(sorted((out / "pictures").glob("*.png"))) == VIEWS
    # the same fusion from the written depth maps and the scene's cameras gives the same cloud
    views = {}
    for vid in range(VIEWS):
        cam = read_cam_file(scene / "cams" / f"{vid:08d}_cam.txt")
        views[vid] = ViewDepth(
            read_pfm(out / "depth_est" / f"{vid:08d}.pfm"),
            cam.intrinsics,
            cam.cam_from_world,
            confidence=read_pfm(out / "confidence" / f"{vid:08d}.pfm"),
            image=read_image(scene / "images" / f"{vid:08d}.png"),
        )
    cloud = fuse_depth_maps(views, pairs_from_file(scene / "pair.txt"), FusionConfig(min_confidence=0, min_consistent_views=1))
    assert len(cloud) == len(points) > 0
    np.testing.assert_allclose(points, cloud.points, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(colors, cloud.colors)
    _check_cloud_metrics(json.loads(metrics_path.read_text()), scene, points)


def test_reconstruct_far_from_the_world_origin(tmp_path):
    """A scene whose cameras lie 5e6 units from the world's origin (georeferenced poses; a float32
    step there is 0.5 units): ``mvg reconstruct`` gives the cloud of the same scene near the
    origin, moved by the offset (measured: 2.4e-8 at most; cam files keep every float64 digit,
    where 12 significant digits left points up to 0.01 off)."""
    from conftest import moved_world, skewed
    from mvg.data.io import read_cam_file, write_cam_file
    from mvg.data.synth import generate_scene, write_scene
    from mvg.fusion import read_ply

    offset = np.array([4.5e5, 5.0e6, 100.0])
    scene = generate_scene(5, num_views=4, height=64, width=96)
    clouds = []
    for name, shift in (("near", None), ("far", offset)):
        root = write_scene(scene, tmp_path / name)
        for path in sorted((root / "cams").glob("*_cam.txt")):  # rotations off by 4e-6, as real files give them
            cam = read_cam_file(path)
            pose = skewed(cam.cam_from_world) if shift is None else moved_world(skewed(cam.cam_from_world), shift)
            write_cam_file(path, pose, cam.intrinsics, cam.depth_min, cam.depth_max)
        args = ["reconstruct", "--scene", str(root), "--baseline", "interpolation", "--guidance", "g", "--density", "1",
                "--views", "3", "--min-views", "2", "--device", "cpu", "--out", str(tmp_path / f"{name}-rec")]  # fmt: skip
        assert main(args) == 0
        clouds.append(read_ply(tmp_path / f"{name}-rec" / "fused.ply"))
    (near, near_colours), (far, far_colours) = clouds
    assert len(far) == len(near) > 1000
    error = np.abs(far - offset - near).max(axis=1)
    assert error.max() < 1e-6
    np.testing.assert_array_equal(far_colours, near_colours)


def test_reconstruct_an_rgbd_sequence(tmp_path):
    """``--layout rgbd``: a generated scene written as a DeepVideoMVS-style sequence (mm depth PNGs,
    camera-to-world poses). Interpolating every pixel of each frame's own depth gives that depth
    back, so the depth maps are the sequence's, the metrics are exact and the cloud lies on it."""
    from mvg.commands.reconstruct import fusion_pairs
    from mvg.data import RGBDSequenceDataset, io
    from mvg.data.synth import generate_scene
    from mvg.fusion import read_ply

    scene = generate_scene(6, num_views=6, height=64, width=96)
    seq = tmp_path / "seq"
    for k in range(6):
        io.write_image(seq / "images" / f"{k:05d}.png", scene.images[k])
        io.write_depth_png(seq / "depth" / f"{k:05d}.png", scene.depths[k], 1000.0)
    world_from_cam = np.linalg.inv(scene.cam_from_world)
    (seq / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in m.reshape(-1)) + "\n" for m in world_from_cam))
    (seq / "K.txt").write_text("".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in scene.intrinsics[0]))
    assert np.allclose(scene.intrinsics, scene.intrinsics[0])
    out, metrics = tmp_path / "rec", tmp_path / "rec.json"
    args = ["reconstruct", "--scene", str(seq), "--layout", "rgbd", "--poses", "world_from_cam", "--baseline", "interpolation",
            "--guidance", "g", "--density", "1", "--views", "3", "--min-views", "2", "--out", str(out), "--json", str(metrics),
            "--device", "cpu"]  # fmt: skip
    assert main(args) == 0
    dataset = RGBDSequenceDataset(seq, poses="world_from_cam", num_views=3)
    pairs = fusion_pairs(dataset)
    assert sorted(pairs) == sorted(s.ref for s in dataset.samples) and len(pairs) == 6
    for sample in dataset.samples:
        assert pairs[sample.ref][:2] == list(sample.sources) and sample.ref not in pairs[sample.ref]
        stored = io.read_depth_png(seq / "depth" / f"{sample.ref:05d}.png", 1000.0)
        estimate = io.read_pfm(out / "depth_est" / f"{sample.ref:05d}.pfm")  # named after the frame
        np.testing.assert_allclose(estimate[stored > 0], stored[stored > 0], rtol=1e-6)
    result = json.loads(metrics.read_text())
    assert result["views"] == 6 and result["depth"]["err_rel_0.01"] == 0.0
    points, _ = read_ply(out / "fused.ply")
    assert len(points) == result["points"] > 0.5 * (scene.depths > 0).sum()
    assert result["cloud"]["accuracy"] < 1e-3 * result["cloud"]["scale"]


def _check_cloud_metrics(metrics, scene, points):
    """The JSON's cloud metrics against the GT cloud back-projected here with numpy."""
    from mvg.data.io import read_cam_file, read_pfm
    from mvg.pointcloud import accuracy_completeness

    reference = []
    for vid in range(VIEWS):
        cam = read_cam_file(scene / "cams" / f"{vid:08d}_cam.txt")
        depth = read_pfm(scene / "depths" / f"{vid:08d}.pfm").astype(np.float64)
        v, u = np.nonzero(depth > 0)
        rays = np.linalg.inv(cam.intrinsics) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
        cam_points = rays * depth[v, u]
        rot, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
        reference.append((rot.T @ (cam_points - t[:, None])).T)
    reference = np.concatenate(reference)
    scale = np.median(np.linalg.norm(reference - reference.mean(0), axis=1))
    expected = accuracy_completeness(points, reference, max_distance=0.1 * scale, threshold=0.01 * scale)
    assert metrics["points"] == len(points) and metrics["views"] == VIEWS
    assert metrics["cloud"]["scale"] == pytest.approx(scale, rel=1e-6)
    for key in ("accuracy", "completeness", "fscore"):
        assert metrics["cloud"][key] == pytest.approx(getattr(expected, key), rel=1e-4, abs=1e-7), key
    assert 0 < metrics["depth"]["err_rel_0.05"] <= 1


def test_demo_with_packaged_checkpoints(workspace, tmp_path, monkeypatch, capsys):
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    (ckpts / "recommended.pt").write_bytes(workspace["ckpt"].read_bytes())
    unguided = tmp_path / "unguided"
    assert main(_train_args(workspace["scene"], unguided, workspace["config"], "--guidance", "none", "--iters", "1")) == 0
    (ckpts / "patchmatchnet-dtu.pt").write_bytes((unguided / "last.pt").read_bytes())
    monkeypatch.setattr("mvg.packaged.checkpoint_dir", lambda: ckpts)
    capsys.readouterr()
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--height", str(HEIGHT), "--width", str(WIDTH), "--scene-views", str(VIEWS)]
    assert main([*args, "--min-confidence", "0", "--min-views", "1", "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "unguided" in printed and "guided" in printed and "accuracy" in printed
    # the tables' columns name their checkpoints and hints; an unguided network has none
    assert printed.startswith(
        "unguided: patchmatchnet-dtu.pt: mvsnet (unguided), hints none\n"
        "guided:   recommended.pt: mvsnet (guided), hints fmvg at density 0.05\n"
    )
    assert "hints none at density" not in printed
    for name in ("guided.ply", "unguided.ply", "metrics.json", "scene/pair.txt"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "panels").glob("*.png")) == [f"{v:08d}.png" for v in range(VIEWS)]
    result = json.loads((out / "metrics.json").read_text())
    assert result["checkpoints"] == {"unguided": str(ckpts / "patchmatchnet-dtu.pt"), "guided": str(ckpts / "recommended.pt")}
    assert set(result["depth"]) == {"guided", "unguided"}
    assert SPEC_KEYS <= set(result["depth"]["guided"])
    assert result["depth"]["guided"]["images"] == VIEWS


# --- bad input: one line on stderr, exit code 2, no traceback ----------------------------------


def _error_lines(capsys) -> list[str]:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line and not LOG_LINE.match(line)]


def _one_view_scene(root: Path) -> Path:
    from mvg.data.io import ViewPair, write_pair_file

    scene = make_tiny_scene(root / "one", num_views=2)
    write_pair_file(scene / "pair.txt", [ViewPair(0, (), ())])
    return scene


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing_ckpt", "checkpoint file not found"),
        ("corrupt_ckpt", r"corrupt\.pt: not a torch checkpoint \(unknown format"),
        ("other_model", "checkpoint of model 'mvsnet', expected 'cas_mvsnet'"),
        ("density", r"density: expected a fraction in \[0, 1\], got 1.5"),
        ("unknown_model", "unknown name 'resnet'"),
        ("one_view", "at least 2 views"),
        ("missing_data", "not found"),
        ("missing_config", "config file not found"),
        ("bad_threshold", "min_confidence"),
        ("no_packaged_ckpt", r"patchmatchnet-dtu\.pt: packaged checkpoint not found"),
        ("rgbd_without_poses", "poses: the rgbd layout needs"),
        ("bad_frames", r"frames: no frame named '9' \(the 3 frames are 00000000 \.\.\. 00000002\)"),
    ],
)
def test_bad_input_is_one_clear_line(case, message, workspace, tmp_path, monkeypatch, capsys):
    scene, ckpt, config = str(workspace["scene"]), str(workspace["ckpt"]), workspace["config"]
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint")
    argv = {
        "missing_ckpt": ["eval", "--ckpt", str(tmp_path / "nope.pt"), "--data", scene],
        "corrupt_ckpt": ["eval", "--ckpt", str(corrupt), "--data", scene],
        "other_model": _train_args(workspace["scene"], tmp_path / "o", config, "--model", "cas_mvsnet", "--init", ckpt),
        "density": _train_args(workspace["scene"], tmp_path / "d", config, "--density", "1.5"),
        "unknown_model": _train_args(workspace["scene"], tmp_path / "u", config, "--model", "resnet", "--iters", "1"),
        "one_view": ["reconstruct", "--scene", str(_one_view_scene(tmp_path)), "--ckpt", ckpt, "--out", str(tmp_path / "r")],
        "missing_data": ["eval", "--ckpt", ckpt, "--data", str(tmp_path / "nothing")],
        "missing_config": ["train", "--config", str(tmp_path / "no.yaml"), "--data", scene],
        "bad_threshold": ["reconstruct", "--scene", scene, "--ckpt", ckpt, "--min-confidence", "2", "--out", str(tmp_path / "r")],
        "bad_frames": ["eval", "--ckpt", ckpt, "--data", scene, "--frames", "2:9"],
        "no_packaged_ckpt": ["demo", "--out", str(tmp_path / "demo")],
        "rgbd_without_poses": ["eval", "--ckpt", ckpt, "--data", scene, "--layout", "rgbd"],
    }[case]
    monkeypatch.setattr("mvg.packaged.checkpoint_dir", lambda: tmp_path / "empty")
    capsys.readouterr()
    assert main(argv) == 2
    lines = _error_lines(capsys)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"mvg {argv[0]}: error: ")
    assert re.search(message, lines[0]), lines[0]


def test_reconstruct_needs_an_output_folder(workspace, capsys):
    """No default output folder: the scene's folder may be shared or read-only data."""
    scene = workspace["scene"]
    before = sorted(p.name for p in scene.iterdir())
    with pytest.raises(SystemExit) as info:
        main(["reconstruct", "--scene", str(scene), "--ckpt", str(workspace["ckpt"])])
    assert info.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == "mvg reconstruct: error: the following arguments are required: --out"
    assert sorted(p.name for p in scene.iterdir()) == before


def test_version_names_mvg_its_core_and_the_installed_dependencies(capsys):
    from importlib.metadata import version

    import mvg
    from mvg import _core

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"mvg {mvg.__version__} (core {_core.__version__}; python ")
    assert f"numpy {version('numpy')}" in line and f"torch {version('torch')}" in line
