"""DTU scan 24 reconstructed with guidance from its own SfM points (issue: photos to guided MVS).

One command::

    python experiments/scan24_sfm.py [--scene DIR] [--out DIR] [--ckpt CKPT]

1. ``mvg sfm`` on ../shared/data/dtu-scan24-subset/images (skipped when ``--scene`` exists);
2. ``mvg reconstruct --hints sfm --guidance fmvg`` at 288x384;
3. pictures in ``--out``: the reference image, its single-view SfM hints, the aggregated and
   occlusion-filtered hints of 5 views, the predicted depth, and the fused point cloud splatted
   into the reference camera and into a camera turned by 20 degrees.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

from runner import REPO, RUNS, SHARED_DATA, configure_logging

from mvg import viz
from mvg.data import MVSDataset
from mvg.data.io import read_pfm
from mvg.geometry import project_points


def splat(points: np.ndarray, colors: np.ndarray, intrinsics: np.ndarray, cam_from_world: np.ndarray,
          size: tuple[int, int]) -> np.ndarray:
    """Z-buffered rendering of coloured points (one pixel each) into a camera; ``[H,W,3]`` uint8."""
    h, w = size
    uv, z = project_points(torch.from_numpy(points[None]).double(), torch.from_numpy(intrinsics[None]).double(),
                           torch.from_numpy(cam_from_world[None]).double())  # fmt: skip
    uv, z = uv[0].numpy(), z[0].numpy()
    u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    ok = np.isfinite(u) & np.isfinite(v) & (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z, c = u[ok].astype(int), v[ok].astype(int), z[ok], colors[ok]
    order = np.argsort(-z)  # far first, so nearer points overwrite
    image = np.full((h, w, 3), 255, np.uint8)
    image[v[order], u[order]] = c[order, :3]
    return image


def turned(cam_from_world: np.ndarray, centre: np.ndarray, degrees: float) -> np.ndarray:
    """The camera rotated about the vertical axis of its own frame through ``centre`` (world)."""
    angle = np.deg2rad(degrees)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    centre_cam = cam_from_world[:3, :3] @ centre + cam_from_world[:3, 3]
    about = np.eye(4)
    about[:3, :3] = rot
    about[:3, 3] = centre_cam - rot @ centre_cam
    return about @ cam_from_world


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=RUNS / "data" / "dtu-scan24-sfm")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "images")
    parser.add_argument("--ckpt", type=Path, default=None, help="default: the packaged guided demo network")
    args = parser.parse_args(argv)
    configure_logging()
    mvg = [sys.executable, "-m", "mvg"]
    if not (args.scene / "pair.txt").is_file():
        images = SHARED_DATA / "dtu-scan24-subset" / "images"
        subprocess.run([*mvg, "sfm", "--images", str(images), "--out", str(args.scene), "--single-camera",
                        "--max-image-size", "800"], check=True)  # fmt: skip
    recon = RUNS / "scan24-recon"
    size = ["--data-option", "height=288", "--data-option", "width=384"]
    ckpt = [] if args.ckpt is None else ["--ckpt", str(args.ckpt)]
    if not (recon / "fused.ply").is_file():
        subprocess.run([*mvg, "reconstruct", "--scene", str(args.scene), "--hints", "sfm", "--guidance", "fmvg",
                        "--views", "5", *size, *ckpt, "--out", str(recon)], check=True)  # fmt: skip

    common = dict(num_views=5, height=288, width=384, hint_source="sfm", fixed_hints=True, density=1.0)
    single = MVSDataset(args.scene, guidance="g", **common)[0]
    fused_hints = MVSDataset(args.scene, guidance="fmvg", **common)[0]
    image = single["images"][0].permute(1, 2, 0).numpy()
    lo, hi = float(single["depth_min"]), float(single["depth_max"])
    depth = read_pfm(recon / "depth_est" / f"{int(single['view_ids'][0]):08d}.pfm")
    radius = viz.default_hint_radius(288, 384)
    cloud = trimesh.load(recon / "fused.ply")
    points, colors = np.asarray(cloud.vertices), np.asarray(cloud.colors)
    intrinsics = single["intrinsics"][0].double().numpy()
    cam = single["cam_from_world"][0].double().numpy()
    centre = np.median(points, axis=0)
    panel = viz.grid([
        [("reference image", viz.to_rgb8(image)),
         (f"SfM hints, 1 view ({int((single['hints'] > 0).sum())})", viz.colorize_hints(single["hints"][0], lo, hi, radius=radius)),
         (f"fmvg hints, 5 views ({int((fused_hints['hints'] > 0).sum())})", viz.colorize_hints(fused_hints["hints"][0], lo, hi, radius=radius))],
        [("guided depth", viz.colorize_depth(depth, lo, hi)),
         (f"fused cloud ({len(points)} pts)", splat(points, colors, intrinsics, cam, (288, 384))),
         ("fused cloud, turned 20 deg", splat(points, colors, intrinsics, turned(cam, centre, 20.0), (288, 384)))],
    ])  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    viz.save_png(args.out / "scan24_sfm_guided.png", panel)
    print(f"wrote {args.out / 'scan24_sfm_guided.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
