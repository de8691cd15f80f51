"""Frame selections (``--frames``): the names they select, and datasets that hold only those frames,
exactly as a folder holding only them would."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mvg.data import MVSDataset, RGBDSequenceDataset, io
from mvg.data.frames import select_frames
from mvg.errors import DataError

NAMES = [f"{k:05d}" for k in range(3, 13)]  # 00003 ... 00012


def test_names_ranges_and_numbers_select_frames():
    assert select_frames(NAMES, "00005") == [2]
    assert select_frames(NAMES, "5") == [2]  # digits match by number
    assert select_frames(NAMES, "4:6") == [1, 2, 3]  # both ends included
    assert select_frames(NAMES, "00010:") == [7, 8, 9]
    assert select_frames(NAMES, ":00004") == [0, 1]
    assert select_frames(NAMES, "12, 3,7:8,3") == [0, 4, 5, 9]  # a union, in the sequence's order
    assert select_frames(NAMES, ["00003", "11:"]) == [0, 8, 9]
    assert select_frames(["b", "a", "c"], "a:c") == [1, 2]  # the sequence's order, not the names'


def test_a_frame_list_file(tmp_path):
    listing = tmp_path / "test.txt"
    listing.write_text("# the test part\n00010\n11:12  # the rest\n\n5\n")
    assert select_frames(NAMES, f"@{listing}") == [2, 7, 8, 9]
    assert select_frames(NAMES, f"@{listing},3") == [0, 2, 7, 8, 9]
    listing.write_text(f"@{listing}\n")
    with pytest.raises(ValueError, match="may not name another one"):
        select_frames(NAMES, f"@{listing}")
    with pytest.raises(DataError, match="frame list not found"):
        select_frames(NAMES, f"@{tmp_path / 'none.txt'}")


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("00099", r"no frame named '00099' \(the 10 frames are 00003 \.\.\. 00012\)"),
        ("8:4", "'8:4': 00008 comes after 00004"),
        ("3:4:5", "expected FIRST:LAST"),
        (" , ", "expected frame names or FIRST:LAST ranges"),
    ],
)
def test_bad_selections_say_what_is_wrong(spec, message):
    with pytest.raises(ValueError, match=message):
        select_frames(NAMES, spec)


def test_an_ambiguous_number_needs_the_full_name():
    assert select_frames(["3", "03"], "03") == [1]  # an exact name wins
    with pytest.raises(ValueError, match="'003' matches 2 frames"):
        select_frames(["3", "03"], "003")


# -- datasets ------------------------------------------------------------------------------------


def _write_sequence(root: Path, frames: list[int]) -> Path:
    """A DeepVideoMVS-style sequence of the synthetic scene's ``frames`` (mm depth, camera-to-world)."""
    from mvg.data.synth import generate_scene

    scene = generate_scene(3, num_views=8, height=64, width=96)
    for k in frames:
        io.write_image(root / "images" / f"{k:05d}.png", scene.images[k])
        io.write_depth_png(root / "depth" / f"{k:05d}.png", scene.depths[k], 1000.0)
    world_from_cam = np.linalg.inv(scene.cam_from_world[frames])
    (root / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in m.reshape(-1)) + "\n" for m in world_from_cam))
    (root / "K.txt").write_text("".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in scene.intrinsics[0]))
    return root


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """The 8-frame sequence, and the same sequence with only frames 2-6 in its folder."""
    root = tmp_path_factory.mktemp("frames")
    full = _write_sequence(root / "full", list(range(8)))
    part = _write_sequence(root / "part", [2, 3, 4, 5, 6])
    lines = "00003.png 00002.png 00004.png\n00005.png 00004.png 00006.png\n00006.png 00005.png 00007.png\n00001.png 00000.png 00002.png\n"
    for folder in (full, part):
        (folder / "kf.txt").write_text(lines)
    return full, part


def _same_samples(a, b) -> None:
    assert [(s.ref, s.sources) for s in a.samples] == [(s.ref, s.sources) for s in b.samples]
    assert [a.frame_name(s.ref) for s in a.samples] == [b.frame_name(s.ref) for s in b.samples]
    for index in range(len(a)):
        x, y = a[index], b[index]
        for key, value in x.items():
            if torch.is_tensor(value):
                assert torch.equal(value, y[key]), (index, key)


def test_a_selected_sequence_is_the_folder_of_those_frames(sequences):
    full, part = sequences
    common = dict(poses="world_from_cam", num_views=3, stride=32, guidance="fmvg", density=0.05)
    # sources chosen by pose come from the selected frames only
    _same_samples(RGBDSequenceDataset(full, frames="2:6", **common), RGBDSequenceDataset(part, **common))
    # a keyframe line naming a frame outside the selection is skipped, as the part's folder must
    # skip it (there it would name a missing frame, so the part's file keeps the complete lines)
    (part / "kf-part.txt").write_text("00003.png 00002.png 00004.png\n00005.png 00004.png 00006.png\n")
    selected = RGBDSequenceDataset(full, frames="00002:00006", keyframes="kf.txt", **common)
    _same_samples(selected, RGBDSequenceDataset(part, keyframes="kf-part.txt", **common))
    assert [selected.frame_name(s.ref) for s in selected.samples] == ["00003", "00005"]
    with pytest.raises(DataError, match="line 3: unknown frame '00007.png'"):
        RGBDSequenceDataset(part, keyframes="kf.txt", **common)  # a frame that is not there at all


def test_a_pair_file_keeps_the_selected_sources(sequences):
    full, _ = sequences
    pairs = [io.ViewPair(3, (1, 2, 4), (3.0, 2.0, 1.0)), io.ViewPair(1, (0, 2), (1.0, 1.0)), io.ViewPair(5, (7, 6, 4), (3.0, 2.0, 1.0))]
    io.write_pair_file(full / "pairs.txt", pairs)
    ds = RGBDSequenceDataset(full, poses="world_from_cam", num_views=3, stride=32, keyframes="pairs.txt", frames="2:6")
    # positions in the selection: 00002 is 0, 00003 is 1, ... 00006 is 4
    assert [(ds.frame_name(s.ref), [ds.frame_name(v) for v in s.sources]) for s in ds.samples] == [
        ("00003", ["00002", "00004"]),
        ("00005", ["00006", "00004"]),
    ]


def test_mvsnet_views_are_selected_by_id(tmp_path):
    from test_train import make_tiny_scene

    scene = make_tiny_scene(tmp_path / "scene", num_views=5)
    ranking = {p.ref: p.sources for p in io.read_pair_file(scene / "pair.txt")}
    ds = MVSDataset(scene, num_views=2, guidance="g", density=0.05, frames="1:3")
    assert [s.ref for s in ds.samples] == [1, 2, 3]
    assert all(set(s.sources) <= {1, 2, 3} and s.sources for s in ds.samples)
    for sample in ds.samples:  # the pair file's order among the selected sources
        assert list(sample.sources) == [v for v in ranking[sample.ref] if v in (1, 2, 3)][: len(sample.sources)]
    assert ds.frame_name(3) == "00000003"
    with pytest.raises(ValueError, match="no frame named '7'"):
        MVSDataset(scene, num_views=2, frames="7")


def test_the_hololens_test_part_is_its_own_folder(shared_data, tmp_path):
    """The HoloLens frames 00087-00142 selected from the sequence, against a folder of links to them
    with their poses and the keyframe lines among them (how the experiments once cut it)."""
    src = shared_data("dvmvs-hololens")
    keyframes = "keyframes/keyframe+hololens-dataset+000+nmeas+3"
    frames = sorted(p.stem for p in (src / "images").glob("*.png"))
    kept = frames[84:]
    part = tmp_path / "test-part"
    for sub in ("images", "depth"):
        (part / sub).mkdir(parents=True)
        for stem in kept:
            (part / sub / f"{stem}.png").symlink_to(src / sub / f"{stem}.png")
    poses = (src / "poses.txt").read_text().splitlines()
    (part / "poses.txt").write_text("\n".join(poses[84:]) + "\n")
    shutil.copy(src / "K.txt", part / "K.txt")
    lines = [line for line in (src / keyframes).read_text().splitlines() if all(Path(t).stem in kept for t in line.split())]
    (part / "kf.txt").write_text("\n".join(lines) + "\n")
    common = dict(poses="world_from_cam", num_views=4, guidance="fmvg", density=0.03)
    selected = RGBDSequenceDataset(src, frames="00087:", keyframes=keyframes, **common)
    folder = RGBDSequenceDataset(part, keyframes="kf.txt", **common)
    assert len(selected) == 25
    assert [(s.ref, s.sources) for s in selected.samples] == [(s.ref, s.sources) for s in folder.samples]
    for index in (0, 24):
        x, y = selected[index], folder[index]
        assert all(torch.equal(x[k], y[k]) for k in x if torch.is_tensor(x[k]))


# -- the command line ----------------------------------------------------------------------------


def _rgbd(root: Path, *extra: str) -> list[str]:
    return ["--layout", "rgbd", "--poses", "world_from_cam", "--baseline", "interpolation", "--guidance", "fmvg",
            "--density", "0.05", "--views", "3", "--device", "cpu", *extra]  # fmt: skip


def test_eval_of_selected_frames_is_eval_of_their_folder(sequences, tmp_path):
    import json

    from mvg.cli import main

    full, part = sequences
    for limit in ((), ("--limit", "3")):
        a, b = tmp_path / "a.json", tmp_path / "b.json"
        assert main(["eval", "--data", str(full), *_rgbd(full, "--frames", "2:6", *limit), "--json", str(a)]) == 0
        assert main(["eval", "--data", str(part), *_rgbd(part, *limit), "--json", str(b)]) == 0
        assert json.loads(a.read_text()) == json.loads(b.read_text())
        assert json.loads(a.read_text())["images"] == (3 if limit else 5)
    whole = tmp_path / "whole.json"
    assert main(["eval", "--data", str(full), *_rgbd(full), "--json", str(whole)]) == 0
    assert json.loads(whole.read_text())["images"] == 8


def test_reconstruct_names_its_files_after_the_frames(sequences, tmp_path):
    from mvg.cli import main

    full, _ = sequences
    out = tmp_path / "rec"
    assert main(["reconstruct", "--scene", str(full), *_rgbd(full, "--frames", "00002:", "--limit", "2", "--min-views", "1"), "--out", str(out)]) == 0
    for folder, suffix in (("depth_est", ".pfm"), ("confidence", ".pfm"), ("pictures", ".png")):
        assert sorted(p.name for p in (out / folder).iterdir()) == [f"00002{suffix}", f"00003{suffix}"]
    stored = io.read_depth_png(full / "depth" / "00003.png", 1000.0)
    estimate = io.read_pfm(out / "depth_est" / "00003.pfm")  # interpolating 5 % of the frame's own depth
    valid = stored > 0
    assert np.median(np.abs(estimate[valid] - stored[valid]) / stored[valid]) < 0.01
    assert not any(p.name == "mvg" for p in full.iterdir())  # nothing written into the data


def test_train_on_a_selection_and_resume_it(sequences, tmp_path):
    """``mvg train --frames``: the run's config keeps the selection as written (``2:6`` is no YAML
    number), and a resumed run keeps it."""
    import json

    from mvg.checkpoint import load_checkpoint
    from mvg.cli import main
    from mvg.config import load_config
    from test_train import TINY_OPTIONS

    full, _ = sequences
    config = tmp_path / "tiny.yaml"
    config.write_text("model:\n  name: mvsnet\n  options: " + json.dumps(TINY_OPTIONS) + "\n")
    run = tmp_path / "run"
    args = ["train", "--config", str(config), "--data", str(full), "--layout", "rgbd", "--poses", "world_from_cam",
            "--frames", "2:6", "--views", "3", "--guidance", "fmvg", "--iters", "1", "--device", "cpu", "--out", str(run)]  # fmt: skip
    assert main(args) == 0
    assert load_config(run / "config.yaml").data.options["frames"] == "2:6"
    assert load_checkpoint(run / "last.pt")["config"]["data"]["options"]["frames"] == "2:6"
    assert main(["train", "--resume", str(run / "last.pt"), "--iters", "2", "--device", "cpu"]) == 0
    assert load_checkpoint(run / "last.pt")["config"]["data"]["options"]["frames"] == "2:6"
