"""Guided depth against its own hints: error against hint density, at the data's native size.

For each test set and hint condition, every method is evaluated with ``mvg eval --json`` on the same
samples with the same hints (fmvg: aggregated from every view and occlusion-filtered, seed 0):

- ``interpolation``: the hints linearly interpolated over their Delaunay triangulation, nearest
  hint outside the hull (``mvg eval --baseline interpolation``), no network;
- ``prior``: GuideNet's dense hint prior (``mvg eval --baseline prior``), no network;
- ``bilateral``: plane fits to each pixel's nearest hints weighted by distance and colour
  similarity (``mvg eval --baseline bilateral``), no network (the recommended model's prior without the
  network's depth, on the hints as they are);
- ``recommended``: ``mvg/checkpoints/recommended.pt``;
- ``unguided``: the best unguided network the project has (``--unguided CKPT``; default
  ``mvg/checkpoints/patchmatchnet-dtu.pt``, the upstream DTU-trained PatchmatchNet), run without hints.

Test sets: the HoloLens test part (frames 00087-00142, ``runner.HOLOLENS_PARTS``; 352x512, 4
views, the part no shipped network was fine-tuned on), the synthetic 256x320 test scenes (5 views), and ICL-NUIM living room 1
(480x640, 4 views, exact depth, first ``--icl-limit`` samples). Hint conditions: densities 0,
0.1, 0.5, 1, 3 and 10 %; 3 % with 1 % relative noise and 5 % outliers (``noisy``); 3 % along
scan lines (``lines``); every one on HoloLens, a subset on the others (:data:`SET_CONDITIONS`;
``--conditions`` for more). The targets of the recommended model are checked and printed.

Writes the section "Against interpolation and the upstream weights" of docs/RESULTS.md and the
plot docs/images/density_sweep.png.

    python experiments/density_sweep.py [--unguided CKPT] [--sets hololens synth icl] [--report-only]
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from runner import HOLOLENS, REPO, RESULTS, SHARED_DATA, _mvg, configure_logging, hololens_args, markdown_table
from runner import shown, write_results_section

SECTION = "Against interpolation and the upstream weights"
#: The full tables (docs/results/density.md; runner.RESULT_PAGES).
FULL_SECTION = "Error against hint density: interpolation, prior and networks"
PLOT = REPO / "docs" / "images" / "density_sweep.png"
#: The frames of the HoloLens test part, as the docs name them.
HOLOLENS_FRAMES_SHOWN = "00087-00142"
DENSITIES = (0.0, 0.001, 0.005, 0.01, 0.03, 0.1)
#: condition name -> extra ``mvg eval`` arguments.
CONDITIONS: dict[str, tuple[str, ...]] = {
    **{f"d{d:g}": ("--density", f"{d:g}") for d in DENSITIES},
    "noisy": ("--density", "0.03", "--data-option", "hint_noise=0.01", "--data-option", "hint_outliers=0.05"),
    "lines": ("--density", "0.03", "--data-option", "hint_pattern=lines"),
}
METHODS = ("interpolation", "prior", "bilateral", "recommended", "unguided")
#: The conditions run on each test set by default (the HoloLens test part gets every one).
SET_CONDITIONS = {
    "hololens": tuple(CONDITIONS),
    "synth": ("d0", "d0.005", "d0.03", "noisy"),
    "icl": ("d0", "d0.005", "d0.03"),
}
METRICS = ("err_rel_0.02", "err_rel_0.02_nonhint")
SET_TITLES = {"hololens": "HoloLens test part", "synth": "synthetic test scenes", "icl": "ICL-NUIM"}


def test_sets(icl_limit: int) -> dict[str, tuple[str, ...]]:
    """name -> ``mvg eval`` data arguments."""
    from pretrained import synth256

    return {
        "hololens": (*hololens_args("test"), "--views", "4"),
        "synth": ("--data", synth256(), "--split", "test", "--views", "5"),
        "icl": ("--data", str(SHARED_DATA / "iclnuim-livingroom1-synthetic"), "--layout", "rgbd",
                "--poses", "world_from_cam", "--views", "4", "--data-option", "min_baseline=0.1",
                "--limit", str(icl_limit)),
    }  # fmt: skip


def result_path(method: str, test_set: str, condition: str) -> Path:
    return RESULTS / "density" / f"{method}__{test_set}-{condition}.json"


def run_one(method: str, source: tuple[str, ...], test_set: str, data_args: Sequence[str], condition: str) -> None:
    """One cached evaluation; ``source`` is ``("--ckpt", PATH)`` or ``("--baseline", NAME)``."""
    path = result_path(method, test_set, condition)
    if path.is_file():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    hints = ("--guidance", "fmvg", *CONDITIONS[condition]) if method != "unguided" else ("--guidance", "none")
    _mvg(["eval", *source, *data_args, *hints, "--seed", "0", "--json", str(path)], 2)


def sources(unguided: Path, recommended: Path) -> dict[str, tuple[str, ...]]:
    return {
        "interpolation": ("--baseline", "interpolation"),
        "prior": ("--baseline", "prior"),
        "bilateral": ("--baseline", "bilateral"),
        "recommended": ("--ckpt", str(recommended)),
        "unguided": ("--ckpt", str(unguided)),
    }


def load(method: str, test_set: str, condition: str) -> dict | None:
    path = result_path(method, test_set, "d0" if method == "unguided" else condition)
    return json.loads(path.read_text()) if path.is_file() else None


def table(test_set: str, metric: str) -> str:
    header = ["method", *CONDITIONS]
    rows = []
    for method in METHODS:
        cells: list[object] = [method]
        for condition in CONDITIONS:
            values = load(method, test_set, condition)
            no_hints = (condition == "d0" and method in ("interpolation", "prior")) or (condition != "d0" and method == "unguided")
            cells.append("-" if values is None or no_hints else float(values[metric]))
        rows.append(cells)
    return markdown_table(header, rows)


def target_checks(test_set: str) -> list[str]:
    """The recommended model's targets on ``test_set`` (err_rel_0.02_nonhint), met or missed."""
    metric = "err_rel_0.02_nonhint"
    lines = []
    for condition, factor in (("d0.03", 1.0), ("d0.1", 1.0), ("d0.005", 0.8), ("d0.001", 0.8), ("noisy", 0.8), ("lines", 0.8)):
        ours, interp = load("recommended", test_set, condition), load("interpolation", test_set, condition)
        if ours is None or interp is None:
            continue
        ratio = ours[metric] / max(interp[metric], 1e-12)
        verdict = "met" if ratio <= factor else "missed"
        lines.append(f"- {condition}: recommended {ours[metric]:.4f} vs interpolation {interp[metric]:.4f} "
                     f"= {ratio:.2f}x (target <= {factor:g}x): **{verdict}**")  # fmt: skip
    ours, unguided = load("recommended", test_set, "d0"), load("unguided", test_set, "d0")
    if ours is not None and unguided is not None:
        metric = "err_rel_0.02"
        ratio = ours[metric] / max(unguided[metric], 1e-12)
        verdict = "met" if ratio <= 1.05 else "missed"
        lines.append(f"- no hints: recommended {ours[metric]:.4f} vs unguided {unguided[metric]:.4f} "
                     f"= {ratio:.2f}x (target <= 1.05x): **{verdict}**")  # fmt: skip
    return lines


# -- the plot (mvg.viz: OpenCV; no plotting library is a dependency) ------------------------------

_COLOURS = {"interpolation": (0, 0, 0), "prior": (120, 120, 120), "bilateral": (70, 150, 0), "recommended": (220, 90, 30), "unguided": (40, 60, 220)}
#: Where density 0 sits on the chart's log axis (a decade below its lowest density).
_ZERO_AT = 0.0003


def _panel(test_set: str, metric: str):
    """One chart: ``metric`` against hint density (log axis; no hints at the left edge)."""
    from mvg.viz import line_chart

    def x(density: float) -> float:
        return math.log10(density if density > 0 else _ZERO_AT)

    series, levels = {}, {}
    for method in METHODS:
        values = [(d, load(method, test_set, f"d{d:g}")) for d in DENSITIES]
        if method == "unguided":  # no hints: a level across the chart
            if values[0][1] is not None:
                levels[method] = values[0][1][metric]
            continue
        points = [(x(d), v[metric]) for d, v in values if v is not None and not (d == 0 and method in ("interpolation", "prior", "bilateral"))]
        if points:
            series[method] = points
    ticks = [(x(d), "none" if d == 0 else f"{d * 100:g} %") for d in DENSITIES]
    pixels = "non-hint pixels" if metric.endswith("_nonhint") else "all valid pixels"
    return line_chart(
        series, levels=levels, x_ticks=ticks, colors=_COLOURS, size=(420, 480),
        title=f"{SET_TITLES[test_set]}: {metric.removesuffix('_nonhint')} against hint density",
        y_label=f"fraction of {pixels} more than 2 % off", x_label="hints, fraction of the valid-depth pixels (log)",
    )  # fmt: skip


def plot(test_sets: Sequence[str]) -> Path:
    import numpy as np

    from mvg.viz import save_png

    panels = [_panel(name, "err_rel_0.02_nonhint") for name in test_sets]
    save_png(PLOT, np.concatenate(panels, axis=1))
    return PLOT


#: What the numbers say (rewrite when the rows change).
FINDINGS = """\
**Where each wins.** On the HoloLens test part the recommended model (`mvg/checkpoints/recommended.pt`;
`experiments/recommended.py`) is the best method at every density and condition. It drops outlier
hints, runs the robust DTU-fine-tuned PatchmatchNet on the rest, and fills the hints with plane
fits to each pixel's 12 nearest hints weighted by distance, by colour similarity in the reference
image (5x5 means) and by similarity in *the network's own depth* (`bilateral_mvs`,
`mvg.fills.BILATERAL_MVS`); the upstream DTU PatchmatchNet takes the samples without hints.
Non-hint pixels: 0.1 % 0.245 against interpolation's 0.326 (0.75x), 0.5 % 0.097 vs 0.151 (0.64x),
1 % 0.063 vs 0.106, 3 % 0.032 vs 0.058, 10 % 0.016 vs 0.031, sensor-like hints (3 %, 1 % noise, 5 %
outliers) 0.059 vs 0.141 (0.42x), scan lines 0.062 vs 0.087 (0.71x), and without hints the DTU
network to the bit (0.840). Indoor RGB-D scenes are mostly planes, which plane fits reproduce and a
Delaunay interpolation cuts across; depth edges mostly follow colour edges, and the colour weights
keep the fits from averaging across them (`bilateral`, colour alone on the raw hints: 0.272, 0.110,
0.069, 0.033, 0.016, lines 0.068); where two surfaces share a colour, the network's depth still
tells them apart, even though on its own it is far off (`err_rel_0.02_nonhint` 0.77 at 0.1 %, 0.67 at
0.5 % on the first 8 frames): only its relative changes enter, as a weight, so a network wrong in scale
or by 10 % still marks the edge. That is what the network adds: 0.1 % 0.274 -> 0.245, 0.5 % 0.107
-> 0.097, lines 0.068 -> 0.062 against a colour-only fill of the same cleaned hints. The outlier rejection is
what the noisy column measures (`bilateral` on the raw hints: 0.163). On the 17 test keyframes not
used to choose the fill's settings (cached batches, a numpy fill outside these scripts): 0.1 % 0.218 vs
interpolation 0.291 (0.75x), 0.5 % 0.081 vs 0.128 (0.64x), lines 0.053 vs 0.071 (0.74x), noisy
0.049 vs 0.130 (0.37x). On the synthetic scenes it wins everywhere too (0.5 % 0.112 vs 0.163,
0.69x; 3 % 0.047 vs 0.066; noisy 0.072 vs 0.128), and without hints it is the DTU network (0.184,
ICL-NUIM 0.432). On ICL-NUIM (exact depth, sharp rendered images) it beats interpolation (0.5 %
0.110 vs 0.126, 0.87x; 3 % 0.054 vs 0.059) but *not* its own colour-only fill on the raw hints
(0.106, 0.047): the settings were chosen on HoloLens frames, whose images gain from 5x5 colour
means and a wider reach (`spatial` 0.5), and on ICL-NUIM's sharp images both cost 4-7 % (chosen by
the worst ratio over ICL-NUIM samples 10-19 and the 8 HoloLens frames instead: spatial 0.4, 3x3
means, guide 0.05, ICL-NUIM 0.5 % 0.77x there, but HoloLens 0.1 % 0.81x and lines 0.81x on the
held-out frames, so the recommended model keeps the HoloLens choice). Two per-frame choices between the
HoloLens setting and ICL-NUIM's (1x1 colours, spatial 0.4, guide 0.07) were measured and not kept
(on the first 8 HoloLens test keyframes at 0.1 %, 0.5 % and lines, ICL-NUIM samples 10-19 at 0.5 %;
measured outside these scripts): an image-noise estimate (Immerkær's Laplacian one) does not separate the two sets
(HoloLens 0.43-1.58, ICL-NUIM 1.04-1.16 grey levels of 255), so it is not noise that differs; and a
two-fold cross-validation on each frame's own hints picks the better setting on all 10 ICL-NUIM
samples (1x1: 0.081 vs 0.088) but on HoloLens only on 5 of 8 frames at 0.1 % and at 0.5 % and 1 of 8
on scan lines (the sensor hints it validates against are themselves noisy), so that the chosen fills
lose to the fixed 5x5 setting there (0.5 %: 0.132 vs 0.131). The blend head is untrained (w = 0.998, it takes the prior); a head trained 900 steps on
the plane prior (`experiments/recommended.py --export none`) did not beat its prior."""


def hololens_commands(unguided: Path, recommended: Path) -> str:
    """How to reproduce any cell of the HoloLens table with one ``mvg eval`` (as :func:`run_one` runs it)."""
    data = " ".join(hololens_args("test", check=False, root=shown(HOLOLENS)))
    example = load("interpolation", "hololens", "d0.03")
    value = f" ({example['err_rel_0.02_nonhint']:.4f})" if example is not None else ""
    conditions = "; ".join(f"{name}: `{' '.join(args)}`" for name, args in CONDITIONS.items() if name in ("noisy", "lines"))
    return (
        f"Each HoloLens cell is one command; interpolation at 3 %{value}: `mvg eval --baseline interpolation {data} --views 4 "
        f"--guidance fmvg --density 0.03 --seed 0`. Other rows: `--baseline prior`, `--baseline bilateral`, "
        f"`--ckpt {shown(recommended)}`, unguided `--ckpt {shown(unguided)} --guidance none` (no density); other "
        f"columns: `--density D` (d0.001: `--density 0.001`), {conditions}. The whole table: `python experiments/density_sweep.py`."
    )


def report(test_sets: Sequence[str], unguided: Path, recommended: Path) -> int:
    parts = []
    for name in test_sets:
        parts.append(f"**{name}**, err_rel_0.02_nonhint (pixels without a hint):\n\n{table(name, 'err_rel_0.02_nonhint')}")
        parts.append(f"**{name}**, err_rel_0.02 (all valid pixels):\n\n{table(name, 'err_rel_0.02')}")
        checks = target_checks(name)
        if checks:
            parts.append(f"Targets of the recommended model on {name}:\n\n" + "\n".join(checks))
    body = "\n\n".join(parts)
    body += f"\n\n![error against density](../images/{PLOT.name})\n\n"
    body += f"`unguided` = `{shown(unguided)}` without hints; `recommended` = `{shown(recommended)}`. "
    body += hololens_commands(unguided, recommended)
    body = f"{FINDINGS}\n\n{body}"
    print(body)
    plot(test_sets)
    write_results_section(FULL_SECTION, body)
    short = (f"HoloLens test part (frames {HOLOLENS_FRAMES_SHOWN} of `{shown(HOLOLENS)}`, 25 keyframes at 352x512, 3 sources), "
             "`err_rel_0.02_nonhint`: the share of the valid pixels *without a hint* more than 2 % off (with no hints, "
             f"of every valid pixel):\n\n{table(test_sets[0], 'err_rel_0.02_nonhint')}\n\n")
    short += hololens_commands(unguided, recommended) + "\n\n"
    short += f"![error against density](images/{PLOT.name})\n\n"
    short += ("The recommended model (cleaned hints, their plane-fit prior weighted by colour and by the guided network's own "
              "depth, the upstream DTU PatchmatchNet without hints) beats interpolation at every density, with noisy hints "
              "and on scan lines (non-hint pixels: 0.42-0.75x on HoloLens; 0.57-0.71x on the synthetic scenes; 0.87-0.91x on "
              "ICL-NUIM, where the colour-only fill does better). Full tables and why: "
              "[results/density.md](results/density.md); `python experiments/density_sweep.py`.")
    write_results_section(SECTION, short)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--unguided", type=Path, default=REPO / "mvg" / "checkpoints" / "patchmatchnet-dtu.pt")
    parser.add_argument("--recommended", type=Path, default=REPO / "mvg" / "checkpoints" / "recommended.pt",
                        help="the guided model measured as `recommended` (a candidate's checkpoint before it ships)")
    parser.add_argument("--sets", nargs="+", default=["hololens", "synth", "icl"], choices=["hololens", "synth", "icl"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--icl-limit", type=int, default=10)
    parser.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), help="default: SET_CONDITIONS per set")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    configure_logging()
    if not args.report_only:
        data = test_sets(args.icl_limit)
        srcs = sources(args.unguided, args.recommended)
        for name in args.sets:
            for method in args.methods:
                if method == "recommended" and not Path(srcs[method][1]).is_file():
                    continue
                wanted = args.conditions or SET_CONDITIONS[name]
                for condition in ("d0",) if method == "unguided" else wanted:
                    if condition == "d0" and srcs[method][0] == "--baseline":  # a fill of no hints is nothing
                        continue
                    run_one(method, srcs[method], name, data[name], condition)
    return report(args.sets, args.unguided, args.recommended)


if __name__ == "__main__":
    sys.exit(main())
