"""mvg.data.io: round trips of every format, the files of ../shared/data, and every corrupt-file case."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from mvg.data import io
from mvg.errors import DataError


def _rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    m = np.eye(4)
    m[:3, :3] = q
    m[:3, 3] = rng.normal(size=3) * 5
    return m


K = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- cam files


@pytest.mark.parametrize("offset", [0.0, 5.0e6], ids=["near", "georeferenced"])
def test_cam_file_round_trip_is_exact(tmp_path, offset):
    """Every number reads back as the float64 written, also for a pose 5e6 m from the world's
    origin (12 significant digits would move it by up to 1e-5 m) and depths with many digits."""
    pose = _rigid(np.random.default_rng(0))
    pose[:3, 3] -= pose[:3, :3] @ np.array([offset / 11, offset, offset / 3])
    intrinsics = K + np.random.default_rng(1).uniform(0, 1e-3, (3, 3)) * np.array([[1, 1, 1], [0, 1, 1], [0, 0, 0]])
    depth_min, depth_max = 0.1 + 1e-13, 935.0 / 3
    io.write_cam_file(tmp_path / "c.txt", pose, intrinsics, depth_min, depth_max, depth_num=192)
    cam = io.read_cam_file(tmp_path / "c.txt")
    np.testing.assert_array_equal(cam.cam_from_world, pose)
    np.testing.assert_array_equal(cam.intrinsics, intrinsics)
    assert (cam.depth_min, cam.depth_max, cam.depth_num) == (depth_min, depth_max, 192)
    assert cam.depth_interval == (depth_max - depth_min) / 191


def _cam_text(depth_line: str) -> str:
    return (
        "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n"
        "2892.33 0 823.2\n0 2883.17 619.07\n0 0 1\n\n" + depth_line + "\n"
    )


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("425.0 935.0", (425.0, 935.0)),  # min max
        ("425.0 2.5", (425.0, 425.0 + 2.5 * 191)),  # MVSNet DTU: min interval (192 planes)
        ("425.0 2.5 192", (425.0, 902.5)),  # min interval num
        ("425.0 2.5 192 902.5", (425.0, 902.5)),  # min interval num max (BlendedMVS reads [0], [3])
        ("0.45 0.0013089 192 0.7", (0.45, 0.7)),
    ],
)
def test_cam_file_depth_lines(tmp_path, line, expected):
    (tmp_path / "c.txt").write_text(_cam_text(line))
    cam = io.read_cam_file(tmp_path / "c.txt")
    assert (cam.depth_min, cam.depth_max) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        (_cam_text("425.0"), "depth line has 1 numbers"),  # 16 + 9 + 1: the "11 numbers" case
        (_cam_text("1 2 3 4 5"), "depth line has 5 numbers"),
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n1 2\n", "expected 16 numbers"),
        ("extrinsic\n" + "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\nintrinsic\n1 0 0 0 1\n", "expected 9 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "no 'extrinsic' section"),
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1\n", "truncated cam file: no 'intrinsic' section \\(11 numbers"),  # 11 numbers
        (_cam_text("425 abc"), "'abc' is not a number"),
        (_cam_text("5 -2 192"), r"expected 0 <= depth_min < depth_max, got the range 5 \.\. -377"),
        (_cam_text("-1 2"), r"got the range -1 \.\. 2"),
        (_cam_text("425 0"), r"got the range 425 \.\. 425"),
        (_cam_text("425 935").replace("0 0 0 1\n", "0 0 1 1\n", 1), "last row"),
        (_cam_text("425 935").replace("1 0 0 0\n", "2 0 0 0\n", 1), "not a rigid transform"),
        (_cam_text("425 935").replace("2892.33", "-2892.33"), "fx, fy > 0"),
    ],
)
def test_cam_file_corrupt(tmp_path, text, problem):
    path = tmp_path / "00000003_cam.txt"
    path.write_text(text)
    with pytest.raises(DataError, match=problem) as info:
        io.read_cam_file(path)
    assert info.value.path == path and str(path) in str(info.value)


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(DataError, match="does not exist") as info:
        io.read_cam_file(tmp_path / "nope_cam.txt")
    assert info.value.path == tmp_path / "nope_cam.txt"


def test_write_cam_file_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="cam_from_world"):
        io.write_cam_file(tmp_path / "c.txt", np.eye(3), K, 1.0, 2.0)
    with pytest.raises(ValueError, match="depth_min, depth_max"):
        io.write_cam_file(tmp_path / "c.txt", np.eye(4), K, 2.0, 1.0)
    with pytest.raises(ValueError, match="cam_from_world: expected finite values"):
        io.write_cam_file(tmp_path / "c.txt", np.diag([1.0, 1.0, np.nan, 1.0]), K, 1.0, 2.0)
    with pytest.raises(ValueError, match="intrinsics: expected finite values"):
        io.write_cam_file(tmp_path / "c.txt", np.eye(4), np.where(K == K.max(), np.inf, K), 1.0, 2.0)
    assert not (tmp_path / "c.txt").exists()


# ----------------------------------------------------------------------------- pair files


def test_pair_file_round_trip(tmp_path):
    pairs = [io.ViewPair(0, (2, 1), (8.5, 3.25)), io.ViewPair(1, (0,), (1.0,)), io.ViewPair(2, (), ())]
    io.write_pair_file(tmp_path / "pair.txt", pairs)
    assert io.read_pair_file(tmp_path / "pair.txt") == pairs


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "empty pair file"),
        ("3\n0\n1 1 5.0\n1\n1 0 5.0\n", "header says 3 views"),
        ("2\n0\n2 1 5.0\n1\n1 0 5.0\n", "says 2 sources"),
        ("x\n", "number of views"),
        ("1\n0 1\n1 1 5.0\n", "malformed view entry"),
    ],
)
def test_pair_file_corrupt(tmp_path, text, problem):
    (tmp_path / "pair.txt").write_text(text)
    with pytest.raises(DataError, match=problem) as info:
        io.read_pair_file(tmp_path / "pair.txt")
    assert info.value.path.name == "pair.txt"


# ----------------------------------------------------------------------------- PFM


def _reference_pfm_bytes(array: np.ndarray, little_endian: bool) -> bytes:
    """PFM written by hand (independent of io.write_pfm): rows bottom-to-top."""
    kind = b"PF" if array.ndim == 3 else b"Pf"
    h, w = array.shape[:2]
    scale = b"-1.0" if little_endian else b"1.0"
    fmt = "<f" if little_endian else ">f"
    body = b"".join(struct.pack(fmt, float(v)) for v in np.flipud(array).reshape(-1))
    return kind + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n" + body


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_reads_both_byte_orders_and_flips(tmp_path, shape, little_endian):
    array = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    (tmp_path / "d.pfm").write_bytes(_reference_pfm_bytes(array, little_endian))
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "d.pfm"), array)
    assert io.pfm_shape(tmp_path / "d.pfm") == shape


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path, shape):
    array = np.random.default_rng(2).normal(size=shape).astype(np.float32)
    io.write_pfm(tmp_path / "d.pfm", array)
    assert (tmp_path / "d.pfm").read_bytes() == _reference_pfm_bytes(array, True)
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "d.pfm"), array)


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (_reference_pfm_bytes(np.ones((4, 5), np.float32), True)[:-7], "truncated PFM: 5x4x1 needs 80 data bytes, found 73"),
        (b"Pf\n5 4\n", "truncated PFM header"),
        (b"P6\n5 4\n255\n" + bytes(60), "not a PFM file"),
        (b"Pf\n5 x\n-1\n" + bytes(80), "malformed PFM header"),
        (b"Pf\n0 4\n-1\n", "malformed PFM header"),
        (b"Pf\n4 3\nnan\n" + bytes(48), "malformed PFM header: size 4x3, scale nan"),
    ],
)
def test_pfm_corrupt(tmp_path, data, problem):
    (tmp_path / "00000001.pfm").write_bytes(data)
    with pytest.raises(DataError, match=problem) as info:
        io.read_pfm(tmp_path / "00000001.pfm")
    assert info.value.path.name == "00000001.pfm"


# ----------------------------------------------------------------------------- images and depth PNG


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_image_round_trip_is_rgb(tmp_path, suffix):
    image = np.zeros((6, 8, 3), np.uint8)
    image[..., 0] = 200  # red
    image[2:4, 3:6, 2] = 90
    io.write_image(tmp_path / f"i{suffix}", image)
    back = io.read_image(tmp_path / f"i{suffix}")
    if suffix == ".png":
        np.testing.assert_array_equal(back, image)
    else:
        assert np.abs(back.astype(int) - image).mean() < 10
    raw = cv2.imread(str(tmp_path / f"i{suffix}"))  # OpenCV's BGR: red is the last channel
    assert raw[0, 0, 2] > 150 and raw[0, 0, 0] < 50


def test_grey_image_is_expanded(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), np.full((3, 4), 77, np.uint8))
    assert io.read_image(tmp_path / "g.png").shape == (3, 4, 3)


def test_corrupt_image(tmp_path):
    (tmp_path / "00000002.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DataError, match="cannot decode") as info:
        io.read_image(tmp_path / "00000002.png")
    assert info.value.path.name == "00000002.png"


def test_depth_png_round_trip(tmp_path):
    depth = np.array([[0.0, 1.2344, 7.4], [np.nan, -1.0, 65.535]], np.float32)
    io.write_depth_png(tmp_path / "d.png", depth, 1000.0)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 1234, 7400], [0, 0, 65535]]
    back = io.read_depth_png(tmp_path / "d.png", 1000.0)
    np.testing.assert_allclose(back, [[0, 1.234, 7.4], [0, 0, 65.535]], rtol=1e-6)
    with pytest.raises(ValueError, match="16 bits"):
        io.write_depth_png(tmp_path / "e.png", np.full((2, 2), 70.0), 1000.0)


def test_depth_png_must_be_16_bit(tmp_path):
    cv2.imwrite(str(tmp_path / "00042.png"), np.full((3, 4), 9, np.uint8))
    with pytest.raises(DataError, match="16-bit single-channel") as info:
        io.read_depth_png(tmp_path / "00042.png", 1000.0)
    assert info.value.path.name == "00042.png"


# ----------------------------------------------------------------------------- sparse points


def test_sparse_points_round_trip_and_select(tmp_path):
    uv = np.array([[1.25, 2.5], [10.0, 3.0], [4.0, 4.0]])
    io.write_sparse_points(tmp_path / "h.npz", uv, [1.0, 2.0, 3.0], [2, 5, 1], [0.5, 2.5, 0.1])
    points = io.read_sparse_points(tmp_path / "h.npz")
    np.testing.assert_array_equal(points.uv, uv)
    assert points.uv.dtype == np.float64 and points.depth.dtype == np.float32
    assert points.track_length.dtype == np.int32 and points.reproj_error.dtype == np.float32
    assert points.track_length.tolist() == [2, 5, 1]
    kept = points.select(min_track=2, max_reproj_error=1.0)
    assert kept.depth.tolist() == [1.0] and len(kept) == 1


def test_write_sparse_points_validates(tmp_path):
    with pytest.raises(ValueError, match="uv"):
        io.write_sparse_points(tmp_path / "h.npz", np.zeros((3, 3)), np.ones(3), np.ones(3, int), np.zeros(3))
    with pytest.raises(ValueError, match="track_length"):
        io.write_sparse_points(tmp_path / "h.npz", np.zeros((3, 2)), np.ones(3), np.ones(2, int), np.zeros(3))
    with pytest.raises(ValueError, match="depth"):
        io.write_sparse_points(tmp_path / "h.npz", np.zeros((1, 2)), [-1.0], [2], [0.0])
    assert not (tmp_path / "h.npz").exists()


def test_sparse_points_corrupt(tmp_path):
    np.savez(tmp_path / "00000000.npz", uv=np.zeros((2, 2)), depth=np.ones(2))
    with pytest.raises(DataError, match="missing arrays") as info:
        io.read_sparse_points(tmp_path / "00000000.npz")
    assert info.value.path.name == "00000000.npz"
    np.savez(tmp_path / "00000001.npz", uv=np.zeros((2, 2)), depth=np.ones(3), track_length=np.ones(3), reproj_error=np.ones(3))
    with pytest.raises(DataError, match="inconsistent shapes"):
        io.read_sparse_points(tmp_path / "00000001.npz")
    (tmp_path / "00000002.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataError, match="not a readable .npz"):
        io.read_sparse_points(tmp_path / "00000002.npz")


# ----------------------------------------------------------------------------- RGB-D files


def test_pose_list_and_trajectory_log(tmp_path):
    rng = np.random.default_rng(3)
    poses = np.stack([_rigid(rng) for _ in range(3)])
    (tmp_path / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in p.reshape(-1)) + "\n" for p in poses))
    np.testing.assert_allclose(io.read_pose_list(tmp_path / "poses.txt"), poses, rtol=0, atol=1e-12)
    log_text = "".join(f"{i} {i} {i + 1}\n" + "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in p) for i, p in zip((0, 2, 4), poses))
    (tmp_path / "t.log").write_text(log_text)
    ids, read = io.read_trajectory_log(tmp_path / "t.log")
    assert ids.tolist() == [0, 2, 4]
    np.testing.assert_allclose(read, poses, rtol=0, atol=1e-12)
    (tmp_path / "bad.log").write_text(log_text.rsplit("\n", 2)[0] + "\n")
    with pytest.raises(DataError, match="blocks of 5 lines"):
        io.read_trajectory_log(tmp_path / "bad.log")
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n")
    with pytest.raises(DataError, match="multiple of 16"):
        io.read_pose_list(tmp_path / "bad.txt")


def test_intrinsics_files(tmp_path):
    (tmp_path / "K.txt").write_text("500 0 319.5\n0 510 239.5\n0 0 1\n")
    np.testing.assert_array_equal(io.read_intrinsics_txt(tmp_path / "K.txt"), K[None])
    (tmp_path / "a.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 500, "fy": 510, "cx": 319.5, "cy": 239.5, "depth_scale": 5000}))
    info = io.read_intrinsics_json(tmp_path / "a.json")
    np.testing.assert_array_equal(info.intrinsics, K)
    assert (info.width, info.height, info.depth_scale) == (640, 480, 5000.0)
    # Open3D's PinholeCameraIntrinsic JSON: column-major matrix
    (tmp_path / "b.json").write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": K.T.reshape(-1).tolist()}))
    np.testing.assert_array_equal(io.read_intrinsics_json(tmp_path / "b.json").intrinsics, K)
    (tmp_path / "c.json").write_text(json.dumps({"width": 640, "fx": 1}))
    with pytest.raises(DataError, match="missing key 'height'"):
        io.read_intrinsics_json(tmp_path / "c.json")


# ----------------------------------------------------------------------------- shared data


def test_shared_mvsnet_cams_parse(shared_data):
    for name, (lo, hi) in {"dtu-scan24-subset": (425.0, 902.5), "middlebury-mview-templeRing": (0.45, 0.7)}.items():
        root = shared_data(name)
        pairs = io.read_pair_file(root / "pair.txt")
        cams = [io.read_cam_file(p) for p in sorted((root / "cams").glob("*_cam.txt"))]
        assert len(pairs) == len(cams) and all(len(p.sources) == 10 for p in pairs)
        assert all((c.depth_min, c.depth_max) == pytest.approx((lo, hi)) for c in cams)
    dtu = io.read_cam_file(shared_data("dtu-scan24-subset") / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose(dtu.intrinsics[0, 2], 823.206177)
    index = io.read_view_index(shared_data("dtu-scan24-subset") / "view_index.txt")
    assert index[6] == "images/000015.png" and len(index) == 13


def test_shared_rgbd_files_parse(shared_data):
    holo = shared_data("dvmvs-hololens")
    poses = io.read_pose_list(holo / "poses.txt")
    assert poses.shape == (140, 4, 4)
    np.testing.assert_allclose(io.read_intrinsics_txt(holo / "K.txt")[0, 0, 0], 495.5677570093457)
    depth = io.read_depth_png(holo / "depth" / "00003.png", 1000.0)
    valid = depth[depth > 0]
    assert depth.shape == (360, 540) and 0.5 < valid.size / depth.size < 0.8 and 0.7 < valid.min() and valid.max() < 7.5
    icl = shared_data("iclnuim-livingroom1-synthetic")
    ids, traj = io.read_trajectory_log(icl / "trajectory_subset.log")
    assert ids.tolist() == list(range(0, 211, 2))
    np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-8)
    info = io.read_intrinsics_json(icl / "camera_intrinsic.json")
    assert (info.width, info.height, info.depth_scale) == (640, 480, 1000.0)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_sparse_points_rasterize_to_the_nearest_pixel_and_depth() -> None:
    from mvg.data.transforms import rasterize_points

    uv = np.array([
        [1.2, 0.9],      # -> (row 1, col 1)
        [0.8, 1.4],      # same pixel, nearer: kept
        [3.0, 2.0],      # (2, 3)
        [3.6, 2.0],      # off the 4-wide image
        [-0.6, 0.0],     # off the image
        [np.nan, 1.0],   # a corrupt position: dropped, no cast warning
        [1e300, 1.0],
        [2.0, -np.inf],
        [0.0, 0.0],      # invalid depth: dropped
    ])  # fmt: skip
    depth = np.array([2.0, 1.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 0.0], np.float32)
    want = np.zeros((3, 4), np.float32)
    want[1, 1], want[2, 3] = 1.5, 3.0
    np.testing.assert_array_equal(rasterize_points(uv, depth, 3, 4), want)
