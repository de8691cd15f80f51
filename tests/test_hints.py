"""mvg.hints (the Rust core through its binding) against the independent numpy reference in
tests/hints_reference.py, plus determinism, threads, fork safety, torch and bad input."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

import hints_reference as ref
from conftest import shared_scene
from mvg import hints as H


def random_rotation(rng: np.random.Generator, scale: float) -> np.ndarray:
    """Rodrigues rotation of a random axis-angle vector with std ``scale`` radians."""
    w = rng.normal(0, scale, 3)
    theta = np.linalg.norm(w)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def random_scene(seed: int, b: int = 2, v: int = 4, h: int = 36, w: int = 48):
    """Piecewise-constant random depth (blocks at 1..6 units) seen by jittered cameras."""
    rng = np.random.default_rng(seed)
    blocks = rng.uniform(1, 6, (b, v, h // 6 + 1, w // 6 + 1))
    depth = np.kron(blocks, np.ones((6, 6)))[..., :h, :w].astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0
    k = np.array([[0.9 * w, 0, w / 2 - 0.5], [0, 0.9 * w, h / 2 - 0.5], [0, 0, 1.0]])
    intrinsics = np.broadcast_to(k, (b, v, 3, 3)).copy()
    cam_from_world = np.zeros((b, v, 4, 4))
    for i in range(b):
        for j in range(v):
            cam_from_world[i, j, :3, :3] = random_rotation(rng, 0.05)
            cam_from_world[i, j, :3, 3] = rng.normal(0, 0.3, 3)
            cam_from_world[i, j, 3, 3] = 1
    return depth, intrinsics, cam_from_world


def reference_pipeline(hints, intrinsics, cam_from_world, *, compat, filt, gap=None,
                       surface=True):
    """The numpy reference of aggregate_hints for a ``[B,V,H,W]`` stack."""
    depths, sources = [], []
    for b in range(len(hints)):
        k, e = intrinsics[b], cam_from_world[b]
        if compat is None:
            d, s, dx, dy = ref.aggregate_clean(hints[b], k, e)
            if filt:
                gaps = {"relative_depth_gap": 0.02} if gap is None else {
                    "min_depth_gap": gap, "relative_depth_gap": 0.0}
                removed = ref.filter_clean(d, s, dx, dy, k, e, **gaps,
                                           surface=H.SURFACE_TEST if surface else None)
                d, s = np.where(removed, 0, d), np.where(removed, -1, s)
        else:
            d, s = ref.aggregate_authors(hints[b], k, e)
            if filt:
                removed = ref.zhao_mask(d, k[0], eps=3.0 if gap is None else gap)
                d, s = np.where(removed, 0, d), np.where(removed, -1, s)
        depths.append(d)
        sources.append(s)
    return np.stack(depths), np.stack(sources)


# ----------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("pattern", H.PATTERNS)
def test_sampling_matches_the_reference(pattern):
    depth, _, _ = random_scene(0)
    got = H.sample_hints(depth, 0.2, seed=11, pattern=pattern)
    want = ref.sample(depth, 0.2, 11, pattern)
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.float32 and got.shape == depth.shape
    density = (got > 0).sum() / (depth > 0).sum()
    assert abs(density - 0.2) < 0.05


def test_sampling_noise_and_outliers_match_the_reference():
    depth, _, _ = random_scene(1)
    got = H.sample_hints(depth, 0.5, seed=3, noise=0.05, outliers=0.1)
    want = ref.sample(depth, 0.5, 3, "uniform", 0.05, 0.1)
    np.testing.assert_array_equal(got > 0, want > 0)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    kept = got > 0
    rel = np.abs(got[kept] / depth[kept] - 1)
    assert 0.02 < np.median(rel) < 0.1  # noisy, not copied


def test_sampling_is_deterministic_per_seed_sample_and_view():
    depth, _, _ = random_scene(2)
    a = H.sample_hints(depth, 0.1, seed=5, num_threads=1)
    np.testing.assert_array_equal(a, H.sample_hints(depth, 0.1, seed=5, num_threads=2))
    np.testing.assert_array_equal(a, H.sample_hints(depth, 0.1, seed=5))
    assert not np.array_equal(a, H.sample_hints(depth, 0.1, seed=6))
    # Batch entry 0 of a batch is the unbatched sample; views draw independent masks.
    np.testing.assert_array_equal(a[0], H.sample_hints(depth[0], 0.1, seed=5))
    assert not np.array_equal(a[0, 0] > 0, a[0, 1] > 0)
    # density 0 and 1
    assert not H.sample_hints(depth, 0.0, seed=5).any()
    np.testing.assert_array_equal(H.sample_hints(depth, 1.0, seed=5), depth)


def test_derive_seed_is_stable_and_matches_the_reference():
    assert H.derive_seed(0) == ref.mix64_int(0) == 0xE220A8397B1DCDAF
    for args in [(0, 0, 0), (42, 3, 17), (2**64 - 1, 2**63, 1)]:
        assert H.derive_seed(*args) == ref.derive_seed(*args)
    assert H.derive_seed(1, 0, 1) != H.derive_seed(1, 1, 0)


# ----------------------------------------------------------------------------- aggregation


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("compat", [None, "reference"])
@pytest.mark.parametrize("filt", [None, "occlusion"])
def test_aggregation_matches_the_reference_on_random_scenes(seed, compat, filt):
    depth, k, e = random_scene(10 + seed)
    hints = H.sample_hints(depth, 0.3, seed=seed)
    gap = 0.5 if compat == "reference" else None  # so that the Zhao test fires here
    got, src = H.aggregate_hints(
        hints, k, e, compat=compat, filter=filt, min_depth_gap=gap, return_source=True
    )
    want, want_src = reference_pipeline(hints, k, e, compat=compat, filt=filt, gap=gap)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(src, want_src)
    assert got.dtype == np.float32 and src.dtype == np.int32
    assert (got > 0).sum() > 100
    if filt:
        raw = H.aggregate_hints(hints, k, e, compat=compat, min_depth_gap=gap)
        assert 0 < (raw > 0).sum() - (got > 0).sum()


def test_aggregation_is_thread_independent():
    depth, k, e = random_scene(20, b=3, v=5)
    hints = H.sample_hints(depth, 0.3, seed=1)
    for compat in (None, "reference"):
        runs = [
            H.aggregate_hints(hints, k, e, filter="occlusion", compat=compat, num_threads=n,
                              return_source=True)
            for n in (1, 2, 3)
        ]
        for d, s in runs[1:]:
            np.testing.assert_array_equal(d, runs[0][0])
            np.testing.assert_array_equal(s, runs[0][1])


def test_absolute_and_relative_gaps():
    depth, k, e = random_scene(21)
    hints = H.sample_hints(depth, 0.3, seed=2)
    default = H.aggregate_hints(hints, k, e, filter="occlusion")
    np.testing.assert_array_equal(
        default, H.aggregate_hints(hints, k, e, filter="occlusion", relative_depth_gap=0.02)
    )
    absolute = H.aggregate_hints(hints, k, e, filter="occlusion", min_depth_gap=0.3)
    want, _ = reference_pipeline(hints, k, e, compat=None, filt=True, gap=0.3)
    np.testing.assert_array_equal(absolute, want)
    # The gaps belong to the occlusion test: a huge one disables it, and with the surface
    # test off nothing is removed.
    loose = H.aggregate_hints(hints, k, e, filter="occlusion", min_depth_gap=100.0,
                              surface_test=False)
    np.testing.assert_array_equal(loose, H.aggregate_hints(hints, k, e))


@pytest.mark.parametrize("seed", [3, 4])
def test_occlusion_test_alone_matches_the_reference(seed):
    depth, k, e = random_scene(23 + seed)
    hints = H.sample_hints(depth, 0.3, seed=seed)
    got, src = H.aggregate_hints(hints, k, e, filter="occlusion", surface_test=False,
                                 return_source=True)
    want, want_src = reference_pipeline(hints, k, e, compat=None, filt=True, surface=False)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(src, want_src)
    both = H.aggregate_hints(hints, k, e, filter="occlusion")
    # The surface test only ever removes more.
    assert not ((both > 0) & (got == 0)).any()
    assert (both > 0).sum() < (got > 0).sum()


def _smooth_scene(seed: int, b: int = 2, v: int = 4, h: int = 48, w: int = 64):
    """A slanted plane with two boxes in front (one consistent world), seen by cameras
    around the reference, with sensor-like noise on the source views' hints."""
    rng = np.random.default_rng(seed)
    k = np.array([[0.9 * w, 0, w / 2 - 0.5], [0, 0.9 * w, h / 2 - 0.5], [0, 0, 1.0]])
    planes = [(np.array([0.2, -0.3, 1.0]), 5.0), (np.array([0, 0, 1.0]), 3.0)]
    cams = np.zeros((b, v, 4, 4))
    depth = np.zeros((b, v, h, w), np.float32)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    for i in range(b):
        for j in range(v):
            rot = np.eye(3) if j == 0 else random_rotation(rng, 0.03)
            centre = np.zeros(3) if j == 0 else rng.normal(0, 0.15, 3)
            cams[i, j, :3, :3], cams[i, j, :3, 3], cams[i, j, 3, 3] = rot, -rot @ centre, 1
            rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(k).T @ rot
            best = np.full((h, w), np.inf)
            for normal, offset in planes:
                t = (offset - normal @ centre) / (rays @ normal)
                pts = centre + t[..., None] * rays
                box = (normal[0] == 0) & (np.abs(pts[..., 0]) < 0.8) & (np.abs(pts[..., 1]) < 0.6)
                hit = (t > 0) & ((normal[0] != 0) | box)
                best = np.where(hit & (t < best), t, best)
            depth[i, j] = np.where(np.isfinite(best), best, 0)
    return depth, np.broadcast_to(k, (b, v, 3, 3)).copy(), cams


@pytest.mark.parametrize("seed", [0, 1])
def test_surface_test_matches_the_reference_on_smooth_noisy_scenes(seed):
    depth, k, e = _smooth_scene(seed)
    clean = H.sample_hints(depth[:, :1], 0.05, seed=seed)
    noisy = H.sample_hints(depth[:, 1:], 0.05, seed=seed + 10, noise=0.02, outliers=0.02)
    hints = np.concatenate([clean, noisy], 1)
    got, src = H.aggregate_hints(hints, k, e, filter="occlusion", return_source=True)
    want, want_src = reference_pipeline(hints, k, e, compat=None, filt=True)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(src, want_src)
    # Noise the occlusion test cannot see: projected hints more than 4 % off the truth are
    # mostly removed (about 15 % by the occlusion test alone), those within 1 % kept.
    raw, raw_src = H.aggregate_hints(hints, k, e, return_source=True)
    angle_only = H.aggregate_hints(hints, k, e, filter="occlusion", surface_test=False)
    truth = depth[:, 0]
    judged = (raw > 0) & (raw_src > 0) & (truth > 0)
    error = np.abs(raw / np.where(truth > 0, truth, 1) - 1)
    far, near = judged & (error > 0.04), judged & (error < 0.01)
    assert far.sum() > 40 and near.sum() > 200
    assert (got[far] == 0).mean() > 0.7
    assert (got[far] == 0).mean() > 3 * (angle_only[far] == 0).mean()
    assert (got[near] > 0).mean() > 0.95


@pytest.mark.parametrize("surface", [
    {"window": 9, "gate": 0.3, "tolerance": 0.01, "spread_factor": 2.0, "sigma": 1.5,
     "min_extent": 1.0},
    # Degenerate settings: exact planes and collinear samples sit on the thresholds.
    {"window": 5, "gate": 0.05, "tolerance": 0.0, "spread_factor": 0.0, "sigma": 10.0,
     "min_extent": 0.0},
    {"window": 63, "gate": 0.99, "tolerance": 0.015, "spread_factor": 0.5, "sigma": 0.5,
     "min_extent": 0.25},
])
def test_other_surface_settings_match_the_reference(surface, monkeypatch):
    monkeypatch.setattr(H, "SURFACE_TEST", surface)
    for seed in (1, 2):
        depth, k, e = _smooth_scene(seed) if seed % 2 else random_scene(seed)
        hints = H.sample_hints(depth, 0.2, seed=seed, noise=0.01)
        got = H.aggregate_hints(hints, k, e, filter="occlusion", window=11)
        for b in range(len(hints)):
            d, s, dx, dy = ref.aggregate_clean(hints[b], k[b], e[b])
            removed = ref.filter_clean(d, s, dx, dy, k[b], e[b], window=11, surface=surface)
            np.testing.assert_array_equal(got[b], np.where(removed, 0, d))


def test_the_filter_does_not_depend_on_scene_units():
    """Depths and translations scaled by 2^10 (exact in binary floating point): the default
    (relative) filter keeps exactly the same hints, scaled."""
    depth, k, e = _smooth_scene(5, b=1)
    hints = H.sample_hints(depth, 0.08, seed=3, noise=0.01)
    scaled_e = e.copy()
    scaled_e[..., :3, 3] *= 1024.0
    got, src = H.aggregate_hints(hints, k, e, filter="occlusion", return_source=True)
    got_mm, src_mm = H.aggregate_hints(hints * np.float32(1024), k, scaled_e,
                                       filter="occlusion", return_source=True)
    np.testing.assert_array_equal(src_mm, src)
    np.testing.assert_array_equal(got_mm, got * np.float32(1024))
    raw = H.aggregate_hints(hints, k, e)
    assert 0 < (got > 0).sum() < (raw > 0).sum()


def test_filter_hints_on_an_aggregated_map():
    depth, k, e = random_scene(22)
    hints = H.sample_hints(depth, 0.3, seed=3)
    agg, src = H.aggregate_hints(hints, k, e, return_source=True)
    got, got_src = H.filter_hints(agg, k, e, source=src, return_source=True)
    for b in range(len(agg)):
        zero = np.zeros_like(agg[b])
        removed = ref.filter_clean(agg[b], src[b], zero, zero, k[b], e[b],
                                   surface=H.SURFACE_TEST)
        np.testing.assert_array_equal(got[b], np.where(removed, 0, agg[b]))
        np.testing.assert_array_equal(got_src[b], np.where(removed, -1, src[b]))
    # compat: the same as filtering inside aggregate_hints, with only the reference intrinsics.
    agg_r = H.aggregate_hints(hints, k, e, compat="reference")
    np.testing.assert_array_equal(
        H.filter_hints(agg_r, k[:, 0], compat="reference", min_depth_gap=0.5),
        H.aggregate_hints(hints, k, e, compat="reference", filter="occlusion", min_depth_gap=0.5),
    )


def test_hints_density():
    maps = np.zeros((2, 10, 10), np.float32)
    maps[0, :2] = 1.0
    maps[1, 0, 0] = np.nan
    np.testing.assert_allclose(H.hints_density(maps), [0.2, 0.0])
    assert H.hints_density(maps[0]) == pytest.approx(0.2)


# ----------------------------------------------------------------------------- real data


def test_icl_nuim_frames_match_the_reference_and_the_filter_helps():
    folder = shared_scene("iclnuim-livingroom1-synthetic")
    k, e, depth = ref.load_rgbd_sequence(folder, "iclnuim-livingroom1-synthetic")
    idx = [40, 34, 37, 43, 46]
    hints = H.sample_hints(depth[idx], 0.03, seed=H.derive_seed(0, 40))
    got, src = H.aggregate_hints(hints, k[idx], e[idx], filter="occlusion", return_source=True)
    want, want_src = reference_pipeline(hints[None], k[idx][None], e[idx][None], compat=None,
                                        filt=True)
    np.testing.assert_array_equal(got, want[0])
    np.testing.assert_array_equal(src, want_src[0])
    got_r = H.aggregate_hints(hints, k[idx], e[idx], compat="reference", filter="occlusion",
                              min_depth_gap=0.05)
    want_r, _ = reference_pipeline(hints[None], k[idx][None], e[idx][None], compat="reference",
                                   filt=True, gap=0.05)
    np.testing.assert_array_equal(got_r, want_r[0])
    # Quality on this frame: metric depth, exact ground truth.
    gt = depth[40]
    raw = H.aggregate_hints(hints, k[idx], e[idx])

    def bad_fraction(x):
        judged = (x > 0) & (gt > 0)
        return (judged & (np.abs(x - gt) > 0.02 * gt)).sum() / judged.sum()

    assert (raw > 0).mean() > 2.5 * (hints[0] > 0).mean()  # aggregation adds hints
    assert bad_fraction(got) < 0.5 * bad_fraction(raw)


# ----------------------------------------------------------------------------- torch


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    depth, k, e = random_scene(30)
    t_depth = torch.from_numpy(depth).double()  # float64 input is converted once
    t_hints = H.sample_hints(t_depth, 0.3, seed=4)
    assert isinstance(t_hints, torch.Tensor) and t_hints.dtype == torch.float32
    assert t_hints.device == t_depth.device
    np.testing.assert_array_equal(t_hints.numpy(), H.sample_hints(depth, 0.3, seed=4))
    out, src = H.aggregate_hints(t_hints, torch.from_numpy(k), torch.from_numpy(e).float(),
                                 filter="occlusion", return_source=True)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 36, 48)
    assert src.dtype == torch.int32
    np.testing.assert_array_equal(
        out.numpy(), H.aggregate_hints(t_hints.numpy(), k, e.astype(np.float32), filter="occlusion")
    )
    # Non-contiguous input (a transposed view) gives the same result as its contiguous copy.
    t_view = torch.from_numpy(np.ascontiguousarray(np.swapaxes(depth, -1, -2))).transpose(-1, -2)
    assert not t_view.is_contiguous()
    np.testing.assert_array_equal(H.sample_hints(t_view, 0.3, seed=4).numpy(), t_hints.numpy())
    density = H.hints_density(out)
    assert isinstance(density, torch.Tensor) and density.shape == (2,)


class _HintDataset:
    """Each item samples and aggregates the hints of one random scene (in a worker)."""

    def __init__(self, n: int):
        self.scenes = [random_scene(40 + i, b=1, v=3, h=24, w=32) for i in range(n)]

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, i: int):
        depth, k, e = self.scenes[i]
        hints = H.sample_hints(depth[0], 0.3, seed=H.derive_seed(7, 0, i))
        return H.aggregate_hints(hints, k[0], e[0], filter="occlusion", num_threads=2)


def test_dataloader_workers_fork_and_call_the_core():
    torch = pytest.importorskip("torch")
    data = _HintDataset(6)
    # Use the pool in the parent first, so forked workers inherit a started pool.
    expected = [data[i] for i in range(len(data))]
    loader = torch.utils.data.DataLoader(
        data, batch_size=None, num_workers=2, multiprocessing_context="fork", timeout=120
    )
    got = list(loader)
    assert len(got) == len(expected)
    for g, w in zip(got, expected):
        np.testing.assert_array_equal(np.asarray(g), w)


def test_two_python_threads_call_concurrently():
    depth, k, e = random_scene(50, b=4, v=5, h=60, w=80)
    hints = H.sample_hints(depth, 0.3, seed=1)
    want = H.aggregate_hints(hints, k, e, filter="occlusion", num_threads=1)
    results: dict[int, list[np.ndarray]] = {0: [], 1: []}
    errors: list[BaseException] = []

    def work(slot: int) -> None:
        try:
            for _ in range(5):
                results[slot].append(H.aggregate_hints(hints, k, e, filter="occlusion",
                                                       num_threads=2))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    for slot in results.values():
        assert len(slot) == 5
        for r in slot:
            np.testing.assert_array_equal(r, want)


# ----------------------------------------------------------------------------- bad input


def _valid_inputs():
    depth, k, e = random_scene(60, b=1, v=3, h=12, w=16)
    return depth[0], k[0], e[0]


def _bad_calls():
    """(description, callable, exception type, words the message must contain)."""
    d, k, e = _valid_inputs()
    nan_k = k.copy()
    nan_k[1, 0, 0] = np.nan
    singular = k.copy()  # positive focal lengths, with the skew of a singular matrix
    singular[2, 0, 1], singular[2, 1, 0] = k[2, 1, 1], k[2, 0, 0]
    mirrored = k.copy()
    mirrored[1, 0, 0] *= -1
    nan_e = e.copy()
    nan_e[1, 0, 3] = np.inf
    scaled = e.copy()
    scaled[2, :3, :3] *= 1.5
    agg = H.aggregate_hints(d, k, e)
    return [
        ("hints shape", lambda: H.aggregate_hints(d[0, 0], k, e), ValueError, ["hints", "shape"]),
        ("zero views", lambda: H.aggregate_hints(d[:0], k[:0], e[:0]), ValueError,
         ["hints", "V"]),
        ("intrinsics shape", lambda: H.aggregate_hints(d, k[:2], e), ValueError,
         ["intrinsics", "[3, 3, 3]"]),
        ("poses shape", lambda: H.aggregate_hints(d, k, e[..., :3, :]), ValueError,
         ["cam_from_world", "[3, 4, 4]"]),
        ("non-finite intrinsics", lambda: H.aggregate_hints(d, nan_k, e), ValueError,
         ["intrinsics", "view 1", "NaN"]),
        ("singular intrinsics", lambda: H.aggregate_hints(d, singular, e), ValueError,
         ["intrinsics", "view 2", "singular"]),
        ("negative focal length", lambda: H.aggregate_hints(d, mirrored, e), ValueError,
         ["intrinsics[1]: focal lengths fx = -", "expected fx > 0 and fy > 0"]),
        ("negative focal length, filter", lambda: H.filter_hints(agg, mirrored, e, source=np.zeros(agg.shape, np.int32)),
         ValueError, ["intrinsics[1]: focal lengths fx = -"]),
        ("negative focal length, points", lambda: H.points_to_hints(np.ones((2, 3)), mirrored, e, (12, 16)),
         ValueError, ["intrinsics[1]: focal lengths fx = -"]),
        ("zero focal length", lambda: H.aggregate_hints(d, k * [[[1.0], [0.0], [1.0]]], e), ValueError,
         ["intrinsics[0]: focal lengths", "fy = 0"]),
        ("huge image side", lambda: H.points_to_hints(np.ones((2, 3)), k, e, (2**70, 16)), ValueError,
         ["size: expected", "at most 4294967295"]),
        ("non-finite pose", lambda: H.aggregate_hints(d, k, nan_e), ValueError,
         ["cam_from_world", "view 1"]),
        ("non-rigid pose", lambda: H.aggregate_hints(d, k, scaled), ValueError,
         ["cam_from_world", "view 2", "rigid"]),
        ("density > 1", lambda: H.sample_hints(d, 1.5, seed=0), ValueError, ["density", "[0, 1]"]),
        ("density < 0", lambda: H.sample_hints(d, -0.1, seed=0), ValueError, ["density"]),
        ("density nan", lambda: H.sample_hints(d, float("nan"), seed=0), ValueError, ["density"]),
        ("density str", lambda: H.sample_hints(d, "0.1", seed=0), TypeError, ["density"]),
        ("even window", lambda: H.aggregate_hints(d, k, e, filter="occlusion", window=6),
         ValueError, ["window", "odd"]),
        ("zero window", lambda: H.aggregate_hints(d, k, e, filter="occlusion", window=0),
         ValueError, ["window"]),
        ("negative window", lambda: H.aggregate_hints(d, k, e, filter="occlusion", window=-3),
         ValueError, ["window"]),
        ("window > 63", lambda: H.aggregate_hints(d, k, e, filter="occlusion", window=65),
         ValueError, ["window", "63"]),
        ("surface_test not bool", lambda: H.aggregate_hints(d, k, e, filter="occlusion",
                                                            surface_test="yes"),
         TypeError, ["surface_test"]),
        ("float window", lambda: H.aggregate_hints(d, k, e, filter="occlusion", window=7.0),
         TypeError, ["window"]),
        ("unknown filter", lambda: H.aggregate_hints(d, k, e, filter="median"), ValueError,
         ["filter"]),
        ("unknown compat", lambda: H.aggregate_hints(d, k, e, compat="authors"), ValueError,
         ["compat"]),
        ("unknown pattern", lambda: H.sample_hints(d, 0.1, seed=0, pattern="rings"), ValueError,
         ["pattern"]),
        ("negative seed", lambda: H.sample_hints(d, 0.1, seed=-1), ValueError, ["seed"]),
        ("negative noise", lambda: H.sample_hints(d, 0.1, seed=0, noise=-1), ValueError,
         ["noise"]),
        ("outliers > 1", lambda: H.sample_hints(d, 0.1, seed=0, outliers=2), ValueError,
         ["outliers"]),
        ("negative gap", lambda: H.aggregate_hints(d, k, e, filter="occlusion",
                                                   min_depth_gap=-1), ValueError,
         ["min_depth_gap"]),
        ("relative gap >= 1", lambda: H.aggregate_hints(d, k, e, filter="occlusion",
                                                        relative_depth_gap=1.0), ValueError,
         ["relative_depth_gap"]),
        ("zero threads", lambda: H.aggregate_hints(d, k, e, num_threads=0), ValueError,
         ["num_threads"]),
        # A million threads is not refused by the system: starting them took minutes.
        ("a million threads", lambda: H.sample_hints(d, 0.1, seed=0, num_threads=10**6),
         ValueError, ["num_threads", "[1, 1024]"]),
        ("complex hints", lambda: H.aggregate_hints(d.astype(complex), k, e), TypeError,
         ["hints", "dtype"]),
        ("string depth", lambda: H.sample_hints("depth", 0.1, seed=0), TypeError, ["depth"]),
        ("filter without source", lambda: H.filter_hints(agg, k, e), ValueError, ["source"]),
        ("source out of range", lambda: H.filter_hints(agg, k, e, source=np.full(agg.shape, 7)),
         ValueError, ["source"]),
        ("seed index negative", lambda: H.derive_seed(0, -2), ValueError, ["indices[0]"]),
    ]


@pytest.mark.parametrize("case", range(len(_bad_calls())))
def test_bad_input_raises_a_clear_error(case):
    name, call, exc, words = _bad_calls()[case]
    with pytest.raises(exc) as info:
        call()
    for word in words:
        assert word in str(info.value), f"{name}: {info.value}"


def test_the_binding_refuses_a_thread_count_itself():
    # mvg.hints checks first; the binding must not trust it (a caller of mvg._core directly).
    from mvg import _core

    depth = np.ones((1, 1, 4, 5), np.float32)
    for threads in (0, 1025):
        with pytest.raises(ValueError, match=r"num_threads: expected an integer in \[1, 1024\] or None"):
            _core.sample_hints(depth, 0.5, 0, "uniform", 0.0, 0.0, threads)


def test_bad_input_never_crashes_the_interpreter():
    script = textwrap.dedent(
        """
        import sys
        sys.path.insert(0, "tests")
        import test_hints as t
        n = 0
        for name, call, exc, _ in t._bad_calls():
            try:
                call()
            except exc:
                n += 1
        print("caught", n)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
        cwd=str(ref.__file__).rsplit("/tests/", 1)[0],
    )
    assert proc.returncode == 0, proc.stderr
    assert f"caught {len(_bad_calls())}" in proc.stdout
