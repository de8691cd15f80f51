"""Check ``mvg sfm`` on real calibrated photos: registration, pose accuracy, hint agreement.

One command::

    python experiments/sfm_check.py [--out DIR] [--threads 2]

runs COLMAP SfM (through :mod:`mvg.sfm`) on ``dtu-scan24-subset`` (13 DTU views, downscaled to
``--dtu-max-image-size``) and ``middlebury-mview-templeRing`` (19 views, 640x480), writes each
scene under ``--out``, reads it back with :mod:`mvg.data.io` and reports:

- how many images registered;
- after a similarity (Umeyama) alignment of the SfM camera centres to the provided cameras
  (``pycolmap.estimate_sim3d``): the rotation error (degrees) and the camera-centre error
  (scene units, mm, and percent of the median camera-to-scene distance);
- the part of the rotation error that is one common camera-frame rotation (COLMAP keeps the
  principal point at the image centre, which tilts every camera alike), and what is left;
- hint agreement in the written scene: each view's hints lifted to 3D with its SfM camera and
  projected into its best source views (``pair.txt``); the fraction that lands within 1 px of
  a hint of the source view, and of those the fraction whose depths differ by less than 1 %;
- hint depth against the provided cameras: the SfM point behind each hint, moved into the
  provided world frame by the alignment, has a depth in the provided camera; the relative
  difference to the hint's depth times the alignment scale.

Prints a table and writes ``sfm_check.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a source tree without an install
    sys.path.insert(0, str(REPO_ROOT))

from mvg.data.io import read_cam_file, read_image, read_pair_file, read_sparse_points  # noqa: E402
from mvg.extras import require  # noqa: E402
from mvg.fsutil import atomic_write_text  # noqa: E402
from mvg.sfm import SfmOptions, sfm_scene_from_images  # noqa: E402

log = logging.getLogger("sfm_check")

#: pixel radius and relative depth tolerance of the hint-agreement check
MATCH_RADIUS_PX = 1.0
DEPTH_TOLERANCE = 0.01
#: source views per reference view used by the agreement check
AGREEMENT_SOURCES = 4


@dataclass(frozen=True)
class Dataset:
    name: str
    folder: str
    unit: str  # world unit of the provided cameras
    to_mm: float  # multiply by this to get millimetres
    max_image_size: int | None


def provided_cameras(data: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``image file name -> (cam_from_world [4,4], intrinsics [3,3])`` of the provided cameras."""
    cameras = {}
    for line in (data / "view_index.txt").read_text().splitlines():
        fields = line.split()
        if not fields:
            continue
        cam = read_cam_file(data / "cams" / f"{int(fields[0]):08d}_cam.txt")
        cameras[Path(fields[1]).name] = (cam.cam_from_world, cam.intrinsics)
    return cameras


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """``[..]`` rotation angle of ``[..,3,3]`` rotation matrices, degrees."""
    cosine = (np.trace(rotation, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def lift(hints_uv: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """``[N,3]`` world points of pixels ``[N,2]`` at ``depth [N]`` (pixel centres at integers)."""
    rays = np.linalg.solve(intrinsics, np.c_[hints_uv, np.ones(len(hints_uv))].T).T
    cam_points = rays * depth[:, None]
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return (cam_points - translation) @ rotation


def project(points: np.ndarray, intrinsics: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[N,2]`` and depths ``[N]`` of world points ``[N,3]``."""
    cam_points = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    pixels = cam_points @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return pixels[:, :2] / pixels[:, 2:3], cam_points[:, 2]


def check_dataset(dataset: Dataset, data_root: Path, out: Path, threads: int | None, *, refine_principal_point: bool = False) -> dict:
    pycolmap = require("pycolmap", extra="sfm", command="experiments/sfm_check.py")

    data = data_root / dataset.folder
    scene = out / dataset.name
    options = SfmOptions(
        single_camera=True,
        max_image_size=dataset.max_image_size,
        refine_principal_point=refine_principal_point,
        num_threads=threads,
        seed=0,
    )
    start = time.perf_counter()
    summary = sfm_scene_from_images(data / "images", scene, options, overwrite=True)
    seconds = time.perf_counter() - start

    # Read the written scene back with the project's readers.
    names = (scene / "image_names.txt").read_text().splitlines()
    cams = [read_cam_file(scene / "cams" / f"{view:08d}_cam.txt") for view in range(len(names))]
    hints = [read_sparse_points(scene / "hints" / f"{view:08d}.npz") for view in range(len(names))]
    pairs = {pair.ref: pair.sources for pair in read_pair_file(scene / "pair.txt")}
    sfm_pose = np.stack([cam.cam_from_world for cam in cams])
    sfm_centres = -np.einsum("vji,vj->vi", sfm_pose[:, :3, :3], sfm_pose[:, :3, 3])

    provided = provided_cameras(data)
    gt_pose = np.stack([provided[name][0] for name in names])
    gt_centres = -np.einsum("vji,vj->vi", gt_pose[:, :3, :3], gt_pose[:, :3, 3])

    # Similarity alignment of the SfM centres to the provided ones (Umeyama).
    gt_from_sfm = pycolmap.estimate_sim3d(sfm_centres, gt_centres)
    if gt_from_sfm is None:
        raise RuntimeError(f"{dataset.name}: cannot align {len(names)} camera centres")
    align = gt_from_sfm.matrix()
    scale = float(gt_from_sfm.scale)
    align_rotation = align[:, :3] / scale
    aligned_centres = sfm_centres @ align[:, :3].T + align[:, 3]
    centre_error = np.linalg.norm(aligned_centres - gt_centres, axis=1)
    # Camera rotation in the provided world: R_sfm @ R_align^T; compare with the provided one.
    rotation_error = rotation_angle_deg(np.einsum("vji,vjk->vik", gt_pose[:, :3, :3], sfm_pose[:, :3, :3] @ align_rotation.T))

    # Scene size: median distance from the provided camera centres to the aligned points.
    all_points = np.concatenate([lift(h.uv, h.depth.astype(np.float64), c.intrinsics, c.cam_from_world) for h, c in zip(hints, cams)])
    aligned_points = all_points @ align[:, :3].T + align[:, 3]
    scene_centre = np.median(aligned_points, axis=0)
    camera_distance = float(np.median(np.linalg.norm(gt_centres - scene_centre, axis=1)))

    # The principal point COLMAP keeps at the image centre tilts every camera by about the same
    # rotation: the chordal mean of the camera-frame offsets, and what is left once it is removed.
    offsets = np.einsum("vij,vkj->vik", sfm_pose[:, :3, :3] @ align_rotation.T, gt_pose[:, :3, :3])
    u, _, vt = np.linalg.svd(offsets.mean(axis=0))
    mean_offset = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    residual_rotation = rotation_angle_deg(np.einsum("ji,vjk->vik", mean_offset, offsets))

    # Hint agreement between views in the written scene (its own cameras).
    agreeing, matched, transferred, depth_diffs = 0, 0, 0, []
    for ref in range(len(names)):
        points = lift(hints[ref].uv, hints[ref].depth.astype(np.float64), cams[ref].intrinsics, cams[ref].cam_from_world)
        for src in pairs.get(ref, ())[:AGREEMENT_SOURCES]:
            uv, depth = project(points, cams[src].intrinsics, cams[src].cam_from_world)
            tree = cKDTree(hints[src].uv)
            distance, nearest = tree.query(uv, distance_upper_bound=MATCH_RADIUS_PX)
            found = np.isfinite(distance) & (depth > 0)
            relative = np.abs(depth[found] - hints[src].depth[nearest[found]]) / hints[src].depth[nearest[found]]
            transferred += len(points)
            matched += int(found.sum())
            agreeing += int((relative < DEPTH_TOLERANCE).sum())
            depth_diffs.append(relative)
    depth_diffs_all = np.concatenate(depth_diffs) if depth_diffs else np.zeros(0)

    # Hint depth in the provided cameras: s * hint depth vs the aligned point's provided depth.
    gt_relative = []
    for view, (h, c) in enumerate(zip(hints, cams)):
        world = lift(h.uv, h.depth.astype(np.float64), c.intrinsics, c.cam_from_world) @ align[:, :3].T + align[:, 3]
        gt_depth = world @ gt_pose[view, :3, :3].T[:, 2] + gt_pose[view, 2, 3]
        gt_relative.append(np.abs(scale * h.depth - gt_depth) / gt_depth)
    gt_relative_all = np.concatenate(gt_relative)

    return {
        "dataset": dataset.name,
        "images": summary.num_images,
        "registered": len(summary.registered),
        "unregistered": list(summary.unregistered),
        "points3D": summary.num_points,
        "hints_per_view_median": float(np.median(summary.num_hints)),
        "mean_reproj_error_px": summary.mean_reproj_error,
        "scene_image_size": list(read_image(next((scene / "images").glob("00000000.*"))).shape[1::-1]),
        "rotation_error_deg_median": float(np.median(rotation_error)),
        "rotation_error_deg_max": float(np.max(rotation_error)),
        "centre_error_mm_median": float(np.median(centre_error) * dataset.to_mm),
        "centre_error_mm_max": float(np.max(centre_error) * dataset.to_mm),
        "camera_distance_mm": camera_distance * dataset.to_mm,
        "centre_error_pct_of_distance_median": float(100.0 * np.median(centre_error) / camera_distance),
        "sim3_scale": scale,
        "rotation_common_offset_deg": float(rotation_angle_deg(mean_offset)),
        "rotation_error_deg_median_offset_removed": float(np.median(residual_rotation)),
        "hint_transfers": transferred,
        "hint_transfers_landing_on_hint_fraction": matched / max(transferred, 1),
        "hint_agreement_fraction_of_landed": agreeing / max(matched, 1),
        "hint_transfer_rel_depth_diff_median": float(np.median(depth_diffs_all)) if depth_diffs_all.size else float("nan"),
        "hint_vs_provided_rel_depth_err_median": float(np.median(gt_relative_all)),
        "hint_vs_provided_rel_depth_err_p90": float(np.percentile(gt_relative_all, 90)),
        "seconds": seconds,
        "unit": dataset.unit,
    }


def format_table(results: list[dict]) -> str:
    rows = [
        ("registered / images", lambda r: f"{r['registered']} / {r['images']}"),
        ("3D points", lambda r: f"{r['points3D']}"),
        ("hints per view (median)", lambda r: f"{r['hints_per_view_median']:.0f}"),
        ("scene image size (px)", lambda r: "x".join(map(str, r["scene_image_size"]))),
        ("mean reprojection error (px)", lambda r: f"{r['mean_reproj_error_px']:.3f}"),
        ("rotation error median / max (deg)", lambda r: f"{r['rotation_error_deg_median']:.3f} / {r['rotation_error_deg_max']:.3f}"),
        ("centre error median / max (mm)", lambda r: f"{r['centre_error_mm_median']:.2f} / {r['centre_error_mm_max']:.2f}"),
        ("centre error median (% of cam distance)", lambda r: f"{r['centre_error_pct_of_distance_median']:.3f}"),
        ("camera-to-scene distance (mm)", lambda r: f"{r['camera_distance_mm']:.1f}"),
        ("  common camera rotation offset (deg)", lambda r: f"{r['rotation_common_offset_deg']:.3f}"),
        ("  rotation error, offset removed (deg)", lambda r: f"{r['rotation_error_deg_median_offset_removed']:.3f}"),
        ("hint transfers landing on a hint (1 px)", lambda r: f"{100 * r['hint_transfers_landing_on_hint_fraction']:.1f} %"),
        ("  of those, depth within 1 %", lambda r: f"{100 * r['hint_agreement_fraction_of_landed']:.2f} %"),
        ("transferred hint rel. depth diff (median)", lambda r: f"{r['hint_transfer_rel_depth_diff_median']:.2e}"),
        (
            "hint vs provided cams rel. depth err med / p90",
            lambda r: f"{r['hint_vs_provided_rel_depth_err_median']:.2e} / {r['hint_vs_provided_rel_depth_err_p90']:.2e}",
        ),
        ("SfM time (s)", lambda r: f"{r['seconds']:.1f}"),
    ]
    width = max(len(name) for name, _ in rows)
    columns = [max(len(r["dataset"]), 18) for r in results]
    lines = [f"{'':<{width}}  " + "  ".join(f"{r['dataset']:>{c}}" for r, c in zip(results, columns))]
    for name, cell in rows:
        lines.append(f"{name:<{width}}  " + "  ".join(f"{cell(r):>{c}}" for r, c in zip(results, columns)))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_data = Path(os.environ.get("MVG_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
    parser.add_argument("--data-root", type=Path, default=default_data, help="folder with the shared data sets")
    parser.add_argument("--out", type=Path, default=Path("/tmp/mvg-sfm-check"), help="where the scenes and the JSON go")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for COLMAP")
    parser.add_argument("--refine-principal-point", action="store_true", help="let bundle adjustment refine it")
    parser.add_argument("--dtu-max-image-size", type=int, default=800, help="longest side of the DTU images for SfM and the scene")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")

    datasets = [
        Dataset("dtu-scan24", "dtu-scan24-subset", "mm", 1.0, args.dtu_max_image_size),
        Dataset("templeRing", "middlebury-mview-templeRing", "m", 1000.0, None),
    ]
    results = []
    for dataset in datasets:
        if not (args.data_root / dataset.folder).is_dir():
            log.warning("skipping %s: %s not found", dataset.name, args.data_root / dataset.folder)
            continue
        log.info("SfM on %s", dataset.name)
        result = check_dataset(dataset, args.data_root, args.out, args.threads, refine_principal_point=args.refine_principal_point)
        results.append(result)
    if not results:
        log.error("no data set found under %s", args.data_root)
        return 1
    print(format_table(results))
    atomic_write_text(args.out / "sfm_check.json", json.dumps(results, indent=2) + "\n")
    log.info("wrote %s", args.out / "sfm_check.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
