"""An independent pure-numpy implementation of mvg's hint pipeline, for tests only.

Written from the specification in ``mvg/hints.py`` and ``rust/mvg-core`` docs without calling
the core: dense, vectorised numpy (loops run over views and window offsets, never over pixels),
so it is slow but easy to check by reading. Tests compare the core against it exactly.

Shapes: ``hints``/``depth`` ``[B,V,H,W]`` float32, ``intrinsics`` ``[B,V,3,3]``,
``cam_from_world`` ``[B,V,4,4]``; outputs per sample.
"""

from __future__ import annotations

import numpy as np

M64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15


# ----------------------------------------------------------------------------- randomness


def mix64_int(z: int) -> int:
    """SplitMix64 step on a Python int."""
    z = (z + GOLDEN) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def derive_seed(seed: int, *indices: int) -> int:
    h = mix64_int(seed)
    for i in indices:
        h = mix64_int(h ^ i)
    return h


def _mix64_array(z: np.ndarray) -> np.ndarray:
    z = z + np.uint64(GOLDEN)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def uniform(key: int, counters: np.ndarray) -> np.ndarray:
    """``counter``-th uniform in [0, 1) of the SplitMix64 stream ``key``."""
    c = np.asarray(counters, dtype=np.uint64)
    z = np.uint64(key) + np.uint64(GOLDEN) * c
    return (_mix64_array(z) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def normal(key: int, n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=np.uint64)
    u1 = 1.0 - uniform(key, np.uint64(2) * n)
    u2 = uniform(key, np.uint64(2) * n + np.uint64(1))
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


# ----------------------------------------------------------------------------- sampling


def _lattice(n: int, phase: float, step: float) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    k = 0.0
    while True:
        i = np.floor(phase + k * step)
        if not i < n:
            break
        mask[int(i)] = True
        k += 1.0
    return mask


def _selection(density: float, pattern: str, key: int, h: int, w: int) -> np.ndarray:
    if density <= 0:
        return np.zeros((h, w), dtype=bool)
    phase_key = derive_seed(key, 4)
    if pattern == "uniform":
        return (uniform(derive_seed(key, 0), np.arange(h * w)) < density).reshape(h, w)
    if pattern == "grid":
        step = 1.0 / np.sqrt(density)
        rows = _lattice(h, uniform(phase_key, [0])[0] * step, step)
        cols = _lattice(w, uniform(phase_key, [1])[0] * step, step)
        return rows[:, None] & cols[None, :]
    row_step = np.sqrt(8.0 / density)
    col_step = row_step / 8.0
    if col_step < 1.0:
        row_step, col_step = 1.0 / density, 1.0
    rows = _lattice(h, uniform(phase_key, [0])[0] * row_step, row_step)
    mask = np.zeros((h, w), dtype=bool)
    for line, r in enumerate(np.nonzero(rows)[0]):
        mask[r] = _lattice(w, uniform(phase_key, [1 + line])[0] * col_step, col_step)
    return mask


def sample(depth: np.ndarray, density: float, seed: int, pattern: str = "uniform",
           noise: float = 0.0, outliers: float = 0.0) -> np.ndarray:
    """Reference of ``sample_hints`` on ``[B,V,H,W]``."""
    b_n, v_n, h, w = depth.shape
    out = np.zeros_like(depth, dtype=np.float32)
    for b in range(b_n):
        for v in range(v_n):
            key = derive_seed(seed, b, v)
            d = depth[b, v].astype(np.float32)
            valid = np.isfinite(d) & (d > 0)
            keep = valid & _selection(density, pattern, key, h, w)
            idx = np.arange(h * w).reshape(h, w)
            value = d.astype(np.float64)
            if noise > 0:
                value = value * (1.0 + noise * normal(derive_seed(key, 1), idx))
            if outliers > 0:
                lo, hi = (float(d[valid].min()), float(d[valid].max())) if valid.any() else (0, 0)
                is_out = uniform(derive_seed(key, 2), idx) < outliers
                rand = lo + (hi - lo) * uniform(derive_seed(key, 3), idx)
                value = np.where(is_out, rand, value)
            value32 = value.astype(np.float32)
            keep &= np.isfinite(value32) & (value32 > 0)
            out[b, v] = np.where(keep, value32, 0.0)
    return out


# ----------------------------------------------------------------------------- cameras


def _relative(k_ref, e_ref, k_src, e_src):
    """``A, b, centre`` with ``[X,Y,Z] = A [x,y,1] d + b`` (source pixel -> reference)."""
    r_rel = e_ref[:3, :3] @ np.linalg.inv(e_src[:3, :3])  # not .T: poses are rigid only to ~1e-6
    t_rel = e_ref[:3, 3] - r_rel @ e_src[:3, 3]
    a = k_ref @ r_rel @ np.linalg.inv(k_src)
    return a, k_ref @ t_rel, t_rel


def _apply(a, b, x, y, d):
    return [(a[i, 0] * x + a[i, 1] * y + a[i, 2]) * d + b[i] for i in range(3)]


def _valid(x: np.ndarray) -> np.ndarray:
    return np.isfinite(x) & (x > 0)


# ----------------------------------------------------------------------------- clean aggregation


def aggregate_clean(hints, intrinsics, cam_from_world):
    """One sample ``[V,H,W]``: returns ``depth [H,W] f32, source [H,W] i32, dx, dy [H,W] f32``.

    Nearest wins (f32 depth), ties to the lower view then the earlier row-major pixel; the
    reference's own hints override everything; out-of-image and behind-camera points dropped.
    """
    v_n, h, w = hints.shape
    zs, views, targets, dxs, dys = [], [], [], [], []
    for v in range(1, v_n):
        a, b, _ = _relative(intrinsics[0], cam_from_world[0], intrinsics[v], cam_from_world[v])
        ys, xs = np.nonzero(_valid(hints[v]))
        d = hints[v][ys, xs].astype(np.float64)
        x_, y_, z_ = _apply(a, b, xs.astype(np.float64), ys.astype(np.float64), d)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u, vv = x_ / z_, y_ / z_
            ur, vr = np.round(u), np.round(vv)
            ok = (z_ > 0) & (ur >= 0) & (ur < w) & (vr >= 0) & (vr < h)
            z32 = z_.astype(np.float32)
        ok &= _valid(z32)
        zs.append(z32[ok])
        views.append(np.full(ok.sum(), v))
        targets.append((vr[ok] * w + ur[ok]).astype(np.int64))
        dxs.append((u - ur)[ok].astype(np.float32))
        dys.append((vv - vr)[ok].astype(np.float32))
    depth = np.zeros(h * w, np.float32)
    source = np.full(h * w, -1, np.int32)
    dx = np.zeros(h * w, np.float32)
    dy = np.zeros(h * w, np.float32)
    if zs:
        z, view, t = np.concatenate(zs), np.concatenate(views), np.concatenate(targets)
        ddx, ddy = np.concatenate(dxs), np.concatenate(dys)
        order = np.arange(len(z))  # views in order, row-major within a view
        sort = np.lexsort((order, z, t))  # by target, then depth, then order
        first = np.ones(len(sort), bool)
        first[1:] = t[sort][1:] != t[sort][:-1]
        win = sort[first]
        depth[t[win]] = z[win]
        source[t[win]] = view[win]
        dx[t[win]] = ddx[win]
        dy[t[win]] = ddy[win]
    ref = hints[0].reshape(-1)
    rv = _valid(ref)
    depth[rv] = ref[rv]
    source[rv] = 0
    dx[rv] = 0
    dy[rv] = 0
    return (depth.reshape(h, w), source.reshape(h, w), dx.reshape(h, w), dy.reshape(h, w))


# ----------------------------------------------------------------------------- clean filter


def _shift(x: np.ndarray, oy: int, ox: int, fill) -> np.ndarray:
    """``out[y, x] = x[y + oy, x + ox]`` with ``fill`` outside."""
    h, w = x.shape
    out = np.full_like(x, fill)
    ys, ye = max(0, -oy), min(h, h - oy)
    xs, xe = max(0, -ox), min(w, w - ox)
    if ys < ye and xs < xe:
        out[ys:ye, xs:xe] = x[ys + oy:ye + oy, xs + ox:xe + ox]
    return out


def _occluded(depth, source, dx, dy, intrinsics, cam_from_world, window, min_depth_gap,
              relative_depth_gap) -> np.ndarray:
    """The angle test: a nearer neighbour (by more than the gap) in the window whose order in
    the image disagrees with its order about the centre of the camera that measured ``p``."""
    h, w = depth.shape
    k_inv = np.linalg.inv(intrinsics[0])
    centres = np.array([
        _relative(intrinsics[0], cam_from_world[0], intrinsics[v], cam_from_world[v])[2]
        for v in range(len(intrinsics))
    ])
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    px = uu + dx.astype(np.float64)
    py = vv + dy.astype(np.float64)
    d64 = depth.astype(np.float64)
    pts = [(k_inv[i, 0] * px + k_inv[i, 1] * py + k_inv[i, 2]) * d64 for i in range(3)]
    c = centres[np.clip(source, 0, None)]
    a = [pts[i] - c[..., i] for i in range(3)]
    outlier = np.zeros((h, w), bool)
    r = window // 2
    for oy in range(-r, r + 1):
        for ox in range(-r, r + 1):
            if oy == 0 and ox == 0:
                continue
            dq = _shift(depth, oy, ox, 0.0)
            dq64 = dq.astype(np.float64)
            gap = np.maximum(min_depth_gap,
                             relative_depth_gap * np.maximum(depth, dq).astype(np.float64))
            nearer = (depth > 0) & (dq > 0) & (d64 - dq64 > gap)
            xq = _shift(px, oy, ox, 0.0)
            yq = _shift(py, oy, ox, 0.0)
            qq = [(k_inv[i, 0] * xq + k_inv[i, 1] * yq + k_inv[i, 2]) * dq64 for i in range(3)]
            b = [qq[i] - c[..., i] for i in range(3)]
            du, dv = -ox, -oy  # u_p - u_q, v_p - v_q
            cx = a[0] * b[2] - a[2] * b[0]
            dis_x = (cx < 0) if du > 0 else (cx > 0) if du < 0 else np.zeros_like(nearer)
            ha = np.sqrt(a[0] * a[0] + a[2] * a[2])
            hb = np.sqrt(b[0] * b[0] + b[2] * b[2])
            cy = a[1] * hb - ha * b[1]
            dis_y = (cy < 0) if dv > 0 else (cy > 0) if dv < 0 else np.zeros_like(nearer)
            outlier |= nearer & (dis_x | dis_y)
    return outlier


def _off_surface(depth, source, dx, dy, *, window, gate, tolerance, spread_factor, sigma,
                 min_extent) -> np.ndarray:
    """The surface test: a weighted plane fit, in inverse depth, to the reference's own hints
    in the window within ``gate`` of ``p``'s depth (their mean when fewer than 3, spanning
    less than ``min_extent`` px^2 or collinear), evaluated at ``p``'s sub-pixel position. Sums run over the
    window column by column, top to bottom (the core's order)."""
    ref = np.where(source == 0, depth, np.float32(0))
    d64 = depth.astype(np.float64)
    zero = np.zeros(depth.shape)
    count = np.zeros(depth.shape, np.int64)
    seen = np.zeros(depth.shape, bool)
    sw, sx, sy, sz, sxx, sxy, syy, sxz, syz, szz = (zero.copy() for _ in range(10))
    r = window // 2
    for ox in range(-r, r + 1):
        for oy in range(-r, r + 1):
            dq = _shift(ref, oy, ox, np.float32(0))
            valid = dq > 0
            seen |= valid
            dq64 = dq.astype(np.float64)
            take = valid & (np.abs(d64 - dq64) <= gate * np.maximum(depth, dq).astype(np.float64))
            wq = 1.0 / (1.0 + (ox * ox + oy * oy) / (sigma * sigma))
            z = 1.0 / np.where(take, dq64, 1.0)
            count += take
            sw = np.where(take, sw + wq, sw)
            sx = np.where(take, sx + wq * ox, sx)
            sy = np.where(take, sy + wq * oy, sy)
            sz = np.where(take, sz + wq * z, sz)
            sxx = np.where(take, sxx + wq * ox * ox, sxx)
            sxy = np.where(take, sxy + wq * ox * oy, sxy)
            syy = np.where(take, syy + wq * oy * oy, syy)
            sxz = np.where(take, sxz + wq * ox * z, sxz)
            syz = np.where(take, syz + wq * oy * z, syz)
            szz = np.where(take, szz + wq * z * z, szz)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # Covariances times sw^2 (c_ab = sw s_ab - s_a s_b); the plane's slopes are n / det.
        cxx = sw * sxx - sx * sx
        cxy = sw * sxy - sx * sy
        cyy = sw * syy - sy * sy
        cxz = sw * sxz - sx * sz
        cyz = sw * syz - sy * sz
        half = (cxx - cyy) * 0.5
        smallest = (cxx + cyy) * 0.5 - np.sqrt(half * half + cxy * cxy)
        det = cxx * cyy - cxy * cxy
        plane = (count >= 3) & (smallest >= min_extent * (sw * sw)) & (det > 0)
        nx = np.where(plane, cyy * cxz - cxy * cyz, 0.0)
        ny = np.where(plane, cxx * cyz - cxy * cxz, 0.0)
        scale = np.where(plane, det, 1.0)
        # norm times the fitted inverse depth at p's sub-pixel position.
        norm = sw * scale
        scaled = (sz * scale + nx * (sw * dx.astype(np.float64) - sx)
                  + ny * (sw * dy.astype(np.float64) - sy))
        error = np.abs(d64 * scaled - norm)
        czz = sw * szz - sz * sz
        residual = np.fmax(czz - (nx / scale) * cxz - (ny / scale) * cyz, 0.0)  # as Rust's max
        spread = np.sqrt(residual) / sz
        off = (~(error <= tolerance * norm)) & (error / norm > tolerance + spread_factor * spread)
    return seen & ((count == 0) | ((count > 0) & off))


def filter_clean(depth, source, dx, dy, intrinsics, cam_from_world, *, window=7,
                 min_depth_gap=0.0, relative_depth_gap=0.02, surface=None) -> np.ndarray:
    """Boolean ``[H,W]`` map of the projected hints the clean filter removes (one sample).

    ``surface``: None (the angle test alone) or the surface test's settings (the keys of
    ``mvg.hints.SURFACE_TEST``)."""
    is_hit = (depth > 0) & (source > 0)
    outlier = _occluded(depth, source, dx, dy, intrinsics, cam_from_world, window,
                        min_depth_gap, relative_depth_gap)
    if surface is not None:
        outlier |= _off_surface(depth, source, dx, dy, **surface)
    return outlier & is_hit


# ----------------------------------------------------------------------------- reference mode


def _x86_index(v: np.ndarray, n: int) -> np.ndarray:
    """Round half to even, cast to int64 as x86 does (NaN/out of range -> INT64_MIN), clamp."""
    r = np.round(v)
    ok = np.isfinite(r) & (r >= -(2.0**63)) & (r < 2.0**63)
    return np.where(ok, np.clip(np.where(ok, r, 0), 0, n - 1), 0).astype(np.int64)


def aggregate_authors(hints, intrinsics, cam_from_world):
    """The authors' aggregation of one sample ``[V,H,W]`` -> ``depth, source [H,W]``."""
    v_n, h, w = hints.shape
    clean = np.where(_valid(hints), hints, 0).astype(np.float32)
    value = clean[0].reshape(-1).copy()
    mask = value > 0
    source = np.where(mask, 0, -1).astype(np.int32)
    ys, xs = np.mgrid[0:h, 0:w]
    xs, ys = xs.reshape(-1).astype(np.float64), ys.reshape(-1).astype(np.float64)
    for v in range(1, v_n):
        a, b, _ = _relative(intrinsics[0], cam_from_world[0], intrinsics[v], cam_from_world[v])
        d = clean[v].reshape(-1).astype(np.float64)
        x_, y_, z_ = _apply(a, b, xs, ys, d)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = _x86_index(y_ / z_, h) * w + _x86_index(x_ / z_, w)
            z32 = z_.astype(np.float32)
        valid = (d > 0) & (z32 > 0)
        last = np.full(h * w, -1, np.int64)
        np.maximum.at(last, t, np.arange(h * w))
        written = last >= 0
        take = np.zeros(h * w, bool)
        take[written] = valid[last[written]]
        value[take] = z32[last[take]]
        source[take] = v
        mask |= take
    depth = np.where(mask, value, 0).astype(np.float32)
    return depth.reshape(h, w), np.where(mask, source, -1).reshape(h, w)


KITTI_VELO_TO_CAM = np.array(
    [[0.007, -1, 0, 0], [0.0148, 0, -1, -0.076], [1, 0, 0.0148, -0.271], [0, 0, 0, 1]],
    dtype=np.float32,
)


def zhao_mask(depth, k_ref, *, window=7, eps=3.0) -> np.ndarray:
    """Boolean ``[H,W]`` map of the hints the authors' (Zhao's) filter removes."""
    h, w = depth.shape
    k_inv = np.linalg.inv(k_ref)
    c2v = np.linalg.inv(KITTI_VELO_TO_CAM.astype(np.float64))
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    d64 = depth.astype(np.float64)
    c = [(k_inv[i, 0] * uu + k_inv[i, 1] * vv + k_inv[i, 2]) * d64 for i in range(3)]
    lid = [c2v[i, 0] * c[0] + c2v[i, 1] * c[1] + c2v[i, 2] * c[2] + c2v[i, 3] for i in range(3)]
    rng = np.sqrt(lid[0] * lid[0] + lid[1] * lid[1] + lid[2] * lid[2])
    valid = depth > 0.1
    with np.errstate(divide="ignore", invalid="ignore"):
        yaw = -np.arctan2(lid[1], lid[0])
        pitch = np.arcsin(np.where(valid, lid[2] / rng, 0.0))
    fov_down = 18.0 / 180.0 * np.pi
    fov = fov_down + 3.0 / 180.0 * np.pi
    pxm = np.where(valid, 0.5 * (yaw / np.pi + 1.0), 0.0)
    pym = np.where(valid, 1.0 - (pitch + fov_down) / fov, 0.0)
    out = np.zeros((h, w), bool)
    r = window // 2
    for oy in range(-r, r + 1):
        for ox in range(-r, r + 1):
            dq = _shift(depth, oy, ox, np.float32(0))
            pxq = _shift(pxm, oy, ox, 0.0)
            pyq = _shift(pym, oy, ox, 0.0)
            du, dv = -ox, -oy
            inc_x = ((pxm > pxq) & (du <= 0)) | ((pxm < pxq) & (du >= 0))
            inc_y = ((pym > pyq) & (dv <= 0)) | ((pym < pyq) & (dv >= 0))
            gap = (depth - dq).astype(np.float64) > eps
            out |= valid & (dq > 0.1) & gap & (inc_x | inc_y)
    return out


# ----------------------------------------------------------------------------- real scenes


def load_rgbd_sequence(folder, name: str):
    """``(intrinsics [N,3,3] f64, cam_from_world [N,4,4] f64, depth [N,H,W] f32 metres)`` of
    ``iclnuim-livingroom1-synthetic`` or ``dvmvs-hololens`` in ``folder`` (see PROVENANCE.md:
    both store camera-to-world poses in metres and depth PNGs in millimetres)."""
    import json
    from pathlib import Path

    import cv2

    folder = Path(folder)
    files = sorted((folder / "depth").glob("*.png"))
    depth = np.stack([
        cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0 for f in files
    ])
    if name == "iclnuim-livingroom1-synthetic":
        cam = json.loads((folder / "camera_intrinsic.json").read_text())
        k = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
        rows = [r.split() for r in (folder / "trajectory_subset.log").read_text().splitlines()]
        rows = [r for r in rows if r]
        world_from_cam = np.array(
            [[[float(x) for x in rows[5 * i + 1 + j]] for j in range(4)] for i in range(len(rows) // 5)]
        )
    elif name == "dvmvs-hololens":
        k = np.loadtxt(folder / "K.txt")
        world_from_cam = np.loadtxt(folder / "poses.txt").reshape(-1, 4, 4)
    else:
        raise ValueError(f"name: unknown sequence {name!r}")
    if len(world_from_cam) != len(depth):
        raise ValueError(f"{folder}: {len(world_from_cam)} poses for {len(depth)} depth maps")
    intrinsics = np.broadcast_to(k, (len(depth), 3, 3)).copy()
    return intrinsics, np.linalg.inv(world_from_cam), depth
