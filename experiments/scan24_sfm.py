"""DTU scan 24 reconstructed from its photos alone, guided by its own SfM points.

One command::

    python experiments/scan24_sfm.py [--scene DIR] [--out DIR] [--ckpt CKPT] [--size 288x384] [--name guided]

1. ``mvg sfm`` on ../shared/data/dtu-scan24-subset/images (skipped when ``--scene`` exists);
2. ``mvg reconstruct --hints sfm --guidance fmvg`` (or ``--guidance none``) at ``--size``;
3. pictures in ``--out`` (``scan24_sfm_NAME.png``): a row of the reference image, its single-view
   SfM hints, the hints of 5 views aggregated and then occlusion-filtered, and a row of the
   reference image, the predicted depth and the fused point cloud splatted into the reference
   camera and into a camera turned by 20 degrees (depth and hints with colour bars in the SfM
   model's units, which are COLMAP's arbitrary ones).

``--compare LABEL=NAME:HxW ...`` instead draws earlier runs in one picture, a labelled row each
(``scan24_compare.png``). The picture of docs/RESULTS.md::

    python experiments/scan24_sfm.py --size 576x768 --name guided576     # the packaged recommended model
    python experiments/scan24_sfm.py --ckpt mvg/checkpoints/patchmatchnet-dtu.pt --guidance none \
        --size 576x768 --name dtu-unguided
    python experiments/scan24_sfm.py --compare \
        "recommended model (mvg/checkpoints/recommended.pt), fmvg SfM hints, 576x768=guided576:576x768" \
        "upstream DTU PatchmatchNet, unguided, 576x768=dtu-unguided:576x768"

(each run also writes ``scan24_sfm_NAME.png`` with the hints; the docs keep only the comparison).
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


def reconstruct(scene: Path, recon: Path, ckpt: Path | None, guidance: str, size: tuple[int, int]) -> None:
    """``mvg reconstruct`` of ``scene`` into ``recon`` (skipped when its fused cloud exists)."""
    if (recon / "fused.ply").is_file():
        return
    hints = ["--hints", "sfm", "--guidance", guidance] if guidance != "none" else ["--guidance", "none"]
    ckpt_args = [] if ckpt is None else ["--ckpt", str(ckpt)]
    subprocess.run([sys.executable, "-m", "mvg", "reconstruct", "--scene", str(scene), *hints, "--views", "5",
                    "--data-option", f"height={size[0]}", "--data-option", f"width={size[1]}", *ckpt_args,
                    "--out", str(recon)], check=True)  # fmt: skip


def views(scene: Path, size: tuple[int, int], guidance: tuple[str, ...] = ("g",)) -> list[dict]:
    """The reference sample with the SfM hints of each hint mode of ``guidance`` (``g``: its own
    view's; ``mvg``: 5 views' aggregated; ``fmvg``: and occlusion-filtered)."""
    common = dict(num_views=5, height=size[0], width=size[1], hint_source="sfm", fixed_hints=True, density=1.0)
    return [MVSDataset(scene, guidance=mode, **common)[0] for mode in guidance]


#: The unit of depth in the pictures: the SfM model's (COLMAP's scale is arbitrary).
UNIT = "SfM units"


def reference_tile(single: dict, out_size: tuple[int, int]) -> viz.Tile:
    """The reference image at ``out_size``."""
    image = viz.to_rgb8(single["images"][0])
    return viz.Tile("reference image", viz.resized(image, out_size, smooth=True))


def result_row(recon: Path, single: dict, size: tuple[int, int], out_size: tuple[int, int]) -> list[viz.Tile]:
    """``[reference image, depth, cloud, cloud turned 20 degrees]`` of one reconstruction, at ``out_size``."""
    lo, hi = float(single["depth_min"]), float(single["depth_max"])
    depth = read_pfm(recon / "depth_est" / f"{int(single['view_ids'][0]):08d}.pfm")
    cloud = trimesh.load(recon / "fused.ply")
    points, colors = np.asarray(cloud.vertices), np.asarray(cloud.colors)
    scale = out_size[0] / size[0]
    intrinsics = single["intrinsics"][0].double().numpy().copy()
    intrinsics[:2] *= scale
    cam = single["ref_cam_from_world"].double().numpy()
    centre = np.median(points, axis=0) if len(points) else np.zeros(3)
    return [
        reference_tile(single, out_size),
        viz.Tile(f"depth ({UNIT})", viz.resized(viz.colorize_depth(depth, lo, hi), out_size), viz.Scale("depth", lo, hi)),
        viz.Tile(f"fused cloud ({len(points)} points)", splat(points, colors, intrinsics, cam, out_size)),
        viz.Tile("fused cloud, turned 20 deg", splat(points, colors, intrinsics, turned(cam, centre, 20.0), out_size)),
    ]


def parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, e.g. 576x768, got {text!r}") from None
    return height, width


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=RUNS / "data" / "dtu-scan24-sfm")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "images")
    parser.add_argument("--ckpt", type=Path, default=None, help="default: the packaged guided model (mvg demo's)")
    parser.add_argument("--guidance", default="fmvg", help="fmvg (SfM hints of 5 views), or none (unguided)")
    parser.add_argument("--size", type=parse_size, default=(288, 384), help="HEIGHTxWIDTH of the depth maps")
    parser.add_argument("--name", default="guided", help="pictures go to scan24_sfm_NAME.png")
    parser.add_argument("--compare", nargs="+", metavar="LABEL=NAME:HxW", default=None,
                        help="instead: one picture (scan24_compare.png) of earlier runs, a row each")
    args = parser.parse_args(argv)
    configure_logging()
    if not (args.scene / "pair.txt").is_file():
        images = SHARED_DATA / "dtu-scan24-subset" / "images"
        subprocess.run([sys.executable, "-m", "mvg", "sfm", "--images", str(images), "--out", str(args.scene),
                        "--single-camera", "--max-image-size", "800"], check=True)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    out_size = (288, 384)
    if args.compare:
        rows, labels = [], []
        for item in args.compare:
            label, _, rest = item.rpartition("=")
            name, _, size_text = rest.partition(":")
            size = parse_size(size_text)
            (single,) = views(args.scene, size)
            rows.append(result_row(recon_dir(name), single, size, out_size))
            labels.append(label)
        path = args.out / "scan24_compare.png"
        viz.save_png(path, viz.grid(rows, row_labels=labels))
        print(f"wrote {path}")
        return 0
    recon = recon_dir(args.name)
    reconstruct(args.scene, recon, args.ckpt, args.guidance, args.size)
    single, aggregated, filtered = views(args.scene, args.size, ("g", "mvg", "fmvg"))
    lo, hi = float(single["depth_min"]), float(single["depth_max"])
    radius = viz.default_hint_radius(*args.size)
    image = viz.to_rgb8(single["images"][0])

    def hint_tile(title: str, sample: dict) -> viz.Tile:
        hints = viz.colorize_hints(sample["hints"][0], lo, hi, radius=radius, background=image)
        count = int((sample["hints"] > 0).sum())
        return viz.Tile(f"{title}, {count} px ({UNIT})", viz.resized(hints, out_size), viz.Scale("depth", lo, hi))

    hint_row = [
        reference_tile(single, out_size),
        hint_tile("SfM hints of 1 view", single),
        hint_tile("mvg: of 5 views", aggregated),
        hint_tile("fmvg: occlusion-filtered", filtered),
    ]
    labels = ["the reference view and its hints", f"{args.name}: guidance {args.guidance}, {args.size[0]}x{args.size[1]}"]
    panel = viz.grid([hint_row, result_row(recon, single, args.size, out_size)], row_labels=labels)
    path = args.out / f"scan24_sfm_{args.name}.png"
    viz.save_png(path, panel)
    print(f"wrote {path}")
    return 0


def recon_dir(name: str) -> Path:
    """Where run ``name`` reconstructs (``guided``: the original folder)."""
    return RUNS / ("scan24-recon" if name == "guided" else f"scan24-recon-{name}")


if __name__ == "__main__":
    sys.exit(main())
