"""Guided depth against what a user could use instead: error against hint density, per set.

On every evaluation set of :mod:`guided_sets` (the HoloLens test part, Middlebury 2005/2006 with its
held-out half apart, ICL-NUIM, the synthetic test scenes) and every hint condition of
:data:`guided_sets.CONDITIONS` (densities 0-10 %, sensor-like hints with 1 % noise and 5 %
outliers, scan lines), with the same samples and the same hints for every method (fmvg, seed 0),
this measures per image and averages over images:

- ``interpolation``, ``plane``, ``bilateral``: the no-network fills of the hints
  (:mod:`mvg.baselines`: ``mvg eval --baseline interpolation|prior|bilateral``); ``best fill`` is
  the best of the three in each cell;
- ``unguided``: the upstream DTU-trained PatchmatchNet (``mvg/checkpoints/patchmatchnet-dtu.pt``),
  the best unguided network the project has; its depth does not depend on the hints;
- ``recommended``: ``mvg/checkpoints/recommended.pt`` (:class:`mvg.models.pipeline.HintPipeline`);
- ``fill only``: the same model with its network removed (``candidates=["fill", "raw fill"]``:
  the chooser picks between the fills of the cleaned and of the raw hints); ``network only`` is ``unguided`` (the same model with its hints removed: the
  density-0 column).

The recommended model's network is the unguided one, so its forward pass is run once per sample
(:func:`guided_sets.network_outputs`) and the rest of the model (:meth:`HintPipeline.finish`, what
``forward`` runs after the network) once per condition; ``tests/test_pipeline.py`` checks that
``forward == finish(match)``. Every cell is also one ``mvg eval`` command (printed with the tables).

Writes the first section of docs/RESULTS.md, the full tables in docs/results/density.md and the
plot docs/images/density_sweep.png; results are cached per cell in experiments/results/density/.

    python experiments/density_sweep.py [--sets hololens middlebury icl synth] [--methods ...] [--report-only]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import guided_sets
import numpy as np
import torch
from runner import HOLOLENS, REPO, RESULTS, configure_logging, hololens_args, markdown_table, shown, write_results_section

SECTION = "Guided depth against the fills and the unguided network"
FULL_SECTION = "Error against hint density: the fills, the unguided network and the recommended model"
PLOT = REPO / "docs" / "images" / "density_sweep.png"
RECOMMENDED = REPO / "mvg" / "checkpoints" / "recommended.pt"
UNGUIDED = REPO / "mvg" / "checkpoints" / "patchmatchnet-dtu.pt"
FILLS = ("interpolation", "plane", "bilateral")
METHODS = (*FILLS, "unguided", "fill only", "recommended")
#: What ``mvg eval --baseline`` calls each fill.
BASELINE_NAMES = {"interpolation": "interpolation", "plane": "prior", "bilateral": "bilateral"}
SETS = ("hololens", "middlebury", "icl", "synth")
SET_TITLES = {
    "hololens": "HoloLens test part",
    "middlebury": "Middlebury 2005/2006",
    "middlebury-heldout": "Middlebury, held-out scenes",
    "icl": "ICL-NUIM",
    "synth": "synthetic test scenes",
}
METRIC = "err_rel_0.02_nonhint"
#: Metrics stored per image.
STORED = ("err_rel_0.02", "err_rel_0.02_nonhint", "err_rel_0.02_confident", "err_rel_0.02_unconfident")


def result_path(method: str, test_set: str, condition: str) -> Path:
    return RESULTS / "density" / f"{method.replace(' ', '-')}__{test_set}-{condition}.json"


def models(methods: Sequence[str], net_model: torch.nn.Module) -> dict[str, torch.nn.Module]:
    """The baselines, and the recommended pipeline and its fill-only ablation if ``methods`` name
    either, in eval mode; the recommended model's network must be ``net_model``'s (the cache's)."""
    from mvg.baselines import build_baseline
    from mvg.checkpoint import load_model
    from mvg.models.pipeline import HintPipeline

    out: dict[str, torch.nn.Module] = {name: build_baseline(BASELINE_NAMES[name]).eval() for name in FILLS}
    if "recommended" not in methods and "fill only" not in methods:
        return out
    recommended, _ = load_model(RECOMMENDED, "cpu")
    if not isinstance(recommended, HintPipeline):
        raise TypeError(f"{RECOMMENDED}: expected a hint_pipeline checkpoint, got {recommended.name}")
    cached = net_model.network.state_dict()
    if any(not torch.equal(v, cached[k]) for k, v in recommended.network.state_dict().items()):
        raise ValueError(f"{RECOMMENDED}: its network is not the cached one (guided_sets.pipeline_for_cache)")
    fill_only = HintPipeline(HintPipeline.Config(**{**recommended.config.__dict__, "candidates": ["fill", "raw fill"]}))
    fill_only.load_state_dict(recommended.state_dict())
    out.update({"recommended": recommended.eval(), "fill only": fill_only.eval()})
    return out


def evaluate_cells(test_set: str, condition: str, methods: Sequence[str], net_model, built) -> None:
    """Evaluate ``methods`` on ``test_set`` under ``condition``; one JSON per method (per image)."""
    from mvg.evaluate import DepthMetrics

    todo = [m for m in methods if not result_path(m, test_set, condition).is_file()]
    density = guided_sets.CONDITIONS[condition][0]
    todo = [m for m in todo if (density > 0 and m != "unguided") or (density == 0 and m in ("unguided", "recommended"))]
    if not todo:
        return
    start = time.time()
    per_image: dict[str, list[dict]] = {m: [] for m in todo}
    scenes: list[str] = []
    for index, batch in guided_sets.batches(test_set, condition):
        net = guided_sets.network_outputs(net_model, test_set, index, batch)
        scenes.append(str(batch["scene"][0]) if "scene" in batch else str(index))
        gt = torch.where(batch["mask"].bool(), batch["depth"], torch.zeros_like(batch["depth"]))
        hints = batch["hints"][:, 0] if "hints" in batch else None
        for method in todo:
            with torch.inference_mode():
                if method == "unguided":
                    out = net
                elif method in ("recommended", "fill only"):
                    out = built[method].finish(batch, dict(net))
                else:
                    out = built[method](batch)
            acc = DepthMetrics()
            metrics = acc.update(out["depth"].float(), gt, hints, out["confidence"].float())[0]
            per_image[method].append({k: metrics.get(k) for k in STORED})
    for method in todo:
        path = result_path(method, test_set, condition)
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"set": test_set, "condition": condition, "method": method, "scenes": scenes, "images": per_image[method]}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record) + "\n")
        tmp.replace(path)
    print(f"{test_set} {condition}: {', '.join(todo)} in {time.time() - start:.0f} s", flush=True)


# -- reading the cells ------------------------------------------------------------------------

def _subset(test_set: str) -> tuple[str, tuple[str, ...] | None]:
    """The stored set a reported set reads, and the scenes it keeps (None: all)."""
    if test_set == "middlebury-heldout":
        return "middlebury", guided_sets.MIDDLEBURY_HELDOUT
    return test_set, None


def load(method: str, test_set: str, condition: str, metric: str = METRIC) -> float | None:
    """The per-image mean of ``metric`` in one cell (None: not measured, or no hints to fill)."""
    stored, scenes = _subset(test_set)
    path = result_path(method, stored, "d0" if method == "unguided" else condition)
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    values = [img.get(metric) for img, scene in zip(record["images"], record["scenes"]) if scenes is None or scene in scenes]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def best_fill(test_set: str, condition: str) -> tuple[str, float] | None:
    cells = [(m, load(m, test_set, condition)) for m in FILLS]
    cells = [(m, v) for m, v in cells if v is not None]
    return min(cells, key=lambda c: c[1]) if cells else None


def reference(test_set: str, condition: str) -> float | None:
    """The better of the unguided network and the best fill in one cell (None: neither measured)."""
    fill = best_fill(test_set, condition)
    values = [v for v in (load("unguided", test_set, condition), None if fill is None else fill[1]) if v is not None]
    return min(values) if values else None


def ratio_row(test_set: str, condition: str) -> tuple[float | None, float | None]:
    """``(recommended / min(unguided, best fill), confident half / other half)``."""
    ours, ref = load("recommended", test_set, condition), reference(test_set, condition)
    ratio = None if ours is None or ref is None else ours / max(ref, 1e-12)
    confident = load("recommended", test_set, condition, "err_rel_0.02_confident")
    other = load("recommended", test_set, condition, "err_rel_0.02_unconfident")
    halves = None if confident is None or other is None else confident / max(other, 1e-12)
    return ratio, halves


def crossing(test_set: str) -> str | None:
    """The density condition nearest where the best fill and the unguided network are level."""
    unguided = load("unguided", test_set, "d0")
    if unguided is None:
        return None
    previous = None
    for condition in guided_sets.DENSITY_CONDITIONS[1:]:
        fill = best_fill(test_set, condition)
        if fill is None:
            continue
        if previous is not None and (previous[1] - unguided) * (fill[1] - unguided) <= 0:
            return condition if abs(fill[1] - unguided) < abs(previous[1] - unguided) else previous[0]
        previous = (condition, fill[1])
    return None


def table(test_set: str, metric: str = METRIC) -> str:
    conditions = list(guided_sets.CONDITIONS)
    rows: list[list[object]] = []
    for method in METHODS:
        cells: list[object] = [method]
        for condition in conditions:
            value = load(method, test_set, condition, metric)
            cells.append("-" if value is None else value)
        rows.append(cells)
    best = ["best fill"] + [("-" if (f := best_fill(test_set, c)) is None else f"{f[1]:.4f} ({f[0]})") for c in conditions]
    rows.insert(len(FILLS), best)
    ratios = [ratio_row(test_set, c) for c in conditions]
    rows.append(["recommended / min(unguided, best fill)"] + ["-" if r is None else f"{r:.2f}x" for r, _ in ratios])
    rows.append(["confident half / other half"] + ["-" if h is None else f"{h:.2f}" for _, h in ratios])
    return markdown_table(["method", *(_shown_condition(c) for c in conditions)], rows)


def _shown_condition(condition: str) -> str:
    density, options = guided_sets.CONDITIONS[condition]
    what = f"{density * 100:g} %"
    if "hint_noise" in options:
        what += " noisy"
    if options.get("hint_pattern") == "lines":
        what += " lines"
    return what if density > 0 else "none"


def target_lines(test_set: str) -> list[str]:
    """Each target of the recommended model on ``test_set``: met or missed, with the numbers."""
    lines = []
    for condition in guided_sets.CONDITIONS:
        ratio, halves = ratio_row(test_set, condition)
        if ratio is None:
            continue
        verdict = "met" if ratio <= 1.0 + 1e-9 else "**missed**"
        halves_text = "" if halves is None else f", halves {halves:.2f}" + ("" if halves <= 0.5 else " (**missed**)")
        lines.append(f"{_shown_condition(condition)}: {ratio:.2f}x ({verdict}){halves_text}")
    cross = crossing(test_set)
    if cross is not None:
        ratio, _ = ratio_row(test_set, cross)
        verdict = "met" if ratio is not None and ratio <= 0.85 else "**missed**"
        lines.append(f"crossing near {_shown_condition(cross)}: {ratio:.2f}x (target <= 0.85x: {verdict})")
    else:
        lines.append("no crossing: one of the two is better at every density")
    return lines


# -- the plot (mvg.viz: OpenCV; no plotting library is a dependency) ------------------------------

_COLOURS = {"interpolation": (0, 0, 0), "plane": (120, 120, 120), "bilateral": (70, 150, 0), "fill only": (150, 60, 170),
            "recommended": (220, 90, 30), "unguided": (40, 60, 220)}  # fmt: skip
#: Where density 0 sits on the chart's log axis (left of the lowest density).
_ZERO_AT = 0.00005


def _panel(test_set: str) -> np.ndarray:
    from mvg.viz import line_chart

    def x(density: float) -> float:
        return math.log10(density if density > 0 else _ZERO_AT)

    series, levels = {}, {}
    for method in METHODS:
        if method == "unguided":
            value = load(method, test_set, "d0")
            if value is not None:
                levels[method] = value
            continue
        points = []
        for condition in guided_sets.DENSITY_CONDITIONS[1:]:  # without hints: the unguided level (the same depth)
            density = guided_sets.CONDITIONS[condition][0]
            value = load(method, test_set, condition)
            if value is not None:
                points.append((x(density), value))
        if points:
            series[method] = points
    ticks = [(x(guided_sets.CONDITIONS[c][0]), _shown_condition(c)) for c in guided_sets.DENSITY_CONDITIONS]
    return line_chart(
        series, levels=levels, x_ticks=ticks, colors=_COLOURS, size=(440, 520),
        title=f"{SET_TITLES[test_set]}: err_rel_0.02, non-hint pixels",
        y_label="fraction of non-hint pixels more than 2 % off", x_label="hints, fraction of valid-depth pixels (log; none apart)",
    )  # fmt: skip


def plot(test_sets: Sequence[str]) -> Path:
    from mvg.viz import save_png

    panels = [_panel(name) for name in test_sets]
    save_png(PLOT, np.concatenate(panels, axis=1))
    return PLOT


def commands() -> str:
    """How to reproduce any cell with one ``mvg eval``."""
    data = " ".join(hololens_args("test", check=False, root=shown(HOLOLENS)))
    return (
        f"Each cell is one `mvg eval` command. HoloLens, recommended at 0.1 %: `mvg eval --ckpt {shown(RECOMMENDED)} {data} "
        f"--views 4 --guidance fmvg --density 0.001 --seed 0`; a fill: `--baseline "
        f"interpolation|prior|bilateral` (`prior` is the table's `plane`); unguided: `--ckpt {shown(UNGUIDED)} --guidance none`; "
        f"noisy: `--data-option hint_noise=0.01 --data-option hint_outliers=0.05`; lines: `--data-option hint_pattern=lines`. "
        f"Middlebury: `--data {shown(guided_sets.MIDDLEBURY)} --views 2` (recommended at 0.02 %: 0.3109, as in the table); "
        "the held-out rows are the images of the 8 held-out scenes in that run (`--data-option "
        f"scenes=[{','.join(guided_sets.MIDDLEBURY_HELDOUT)}]` evaluates them alone, but with other hint draws, since hints "
        "are drawn per sample index: 0.3057 against the table's 0.3006 at 0.02 %); ICL-NUIM: `--data {shown(guided_sets.ICL)} "
        "--layout rgbd --poses world_from_cam --views 4 --data-option min_baseline=0.1` (the tables use every 3rd sample); "
        "synthetic: `--data $MVG_RUNS/data/synth256 --split test --views 5`. `mvg eval` prints the confidence halves too. "
        "The whole sweep: `python experiments/density_sweep.py` (after `python experiments/recommended.py`)."
    )


REPORTED = ("hololens", "middlebury", "middlebury-heldout", "icl", "synth")


def report(test_sets: Sequence[str]) -> int:
    reported = [s for s in REPORTED if _subset(s)[0] in test_sets]
    parts = []
    for name in reported:
        parts.append(f"**{SET_TITLES[name]}**, `err_rel_0.02_nonhint` (the share of the valid pixels *without a hint* more "
                     f"than 2 % off; without hints, of every valid pixel), per-image means:\n\n{table(name)}")  # fmt: skip
        parts.append(f"Targets on {SET_TITLES[name]} (recommended against the better of the unguided network and the best "
                     "fill, at most 1.00x; where the two cross, at most 0.85x; confidence halves at most 0.50): "
                     + "; ".join(target_lines(name)) + ".")  # fmt: skip
    body = SUMMARY + "\n\n" + "\n\n".join(parts) + f"\n\n![error against density](../images/{PLOT.name})\n\n{PLOT_NOTE}\n\n" + commands()
    print(body)
    plot([s for s in SETS if s in test_sets])
    write_results_section(FULL_SECTION, body)
    short = [SHORT_SUMMARY, ""]
    header = ["set", *(_shown_condition(c) for c in guided_sets.CONDITIONS)]
    rows = []
    for name in [r for r in reported if r != "middlebury"]:  # the held-out Middlebury scenes stand for it here
        rows.append([f"{SET_TITLES[name]}: recommended"] + [_cell(load("recommended", name, c)) for c in guided_sets.CONDITIONS])
        rows.append(["  min(unguided, best fill)"] + [_cell(reference(name, c)) for c in guided_sets.CONDITIONS])
    short.append(markdown_table(header, rows))
    short.append(f"\n![error against density](images/{PLOT.name}) {PLOT_NOTE}\n")
    short.append("What each part buys, every method, the ablations, the confidence halves, the targets and the command of "
                 "every cell: [results/density.md](results/density.md); `python experiments/density_sweep.py`.")  # fmt: skip
    write_results_section(SECTION, "\n".join(short))
    return 0


def _cell(value: float | None) -> object:
    return "-" if value is None else value


PLOT_NOTE = ("One panel per set; the blue level is the unguided network, which is also the recommended model without hints "
             "(the same depth, to the bit), so the curves start at the lowest density.")

#: The first section's one paragraph (rewrite when the rows change).
SHORT_SUMMARY = (
    "`err_rel_0.02_nonhint` (the share of the valid pixels without a hint more than 2 % off; without hints, of every "
    "valid pixel), per-image means, of the recommended model (`mvg/checkpoints/recommended.pt`: clean the hints, run the "
    "upstream DTU PatchmatchNet, fill the hints, choose per pixel) and of its reference, the better in each cell of the "
    "unguided network and the best of three no-network fills of the same hints. It is at or below the reference in 53 of "
    "the 55 cells of the five sets of results/density.md (0.66-0.80x at 0.02-0.5 % on the Middlebury scenes it never saw, "
    "where matching is strong; 0.46-0.56x "
    "with sensor-like hints) and misses in two: HoloLens at 10 % (1.01x) and the synthetic scan lines at 3 % (1.05x)."
)

#: What the numbers say (rewrite when the rows change).
SUMMARY = """\
`err_rel_0.02_nonhint`, per-image means: the share of the valid pixels without a hint that are more than
2 % off (without hints: of every valid pixel). The recommended model (`mvg/checkpoints/recommended.pt`,
`mvg.models.pipeline.HintPipeline`) cleans the hints, runs the upstream DTU PatchmatchNet, fills the
hints (the cleaned ones, and where the clean-up dropped any, the raw ones too), and chooses per pixel
among the three depths with a small classifier that reads where each can be trusted (the network's
confidence, how well it agrees with the hints around the pixel and over the image, the distance to
the hints, their spread, texture, depth edges, dropped hints). Its reference row is the better, in
each cell, of the unguided network and the best of three no-network fills of the same hints.

It is at most as wrong as that reference in 53 of the 55 cells below (the Middlebury held-out scenes
counted apart) and 0.46-0.99x of it in most: where the images match well and the hints are sparse,
on the real Middlebury stereo pairs, 0.74x at 0.02 % and 0.66x at 0.05 % on the 8 held-out scenes,
where the fill and the network are level; with sensor-like hints 0.46-0.56x at 3 %. Two cells miss:
the HoloLens test part at 10 % (0.0158 against the raw bilateral fill's 0.0157, 1.01x) and the synthetic
scenes' scan lines at 3 % (0.1175 against interpolation's 0.1119, 1.05x: between scan lines a Delaunay
interpolation beats the plane fits; as a fourth candidate of the chooser, trained the same way, it
took that cell to 0.78x but the HoloLens ones at 3 % and 10 % to 1.02x and 1.05x, so it is not one).
Retraining the chooser with the same script and table moves a cell by up to 0.0015 (the training's
float sums are not bit-reproducible across runs). The network's share is the gap between the `fill only` row (the same model without
its network) and the model: at 0.02 % 0.508 -> 0.311 on Middlebury, 0.481 -> 0.180 on the synthetic
scenes, 0.332 -> 0.281 on ICL-NUIM, 0.554 -> 0.541 on HoloLens, where the DTU network is far from its
training domain (0.840 alone). The hints' share is the gap between the `unguided` row (the same model
without hints) and the model. The confidence ranks the errors: the more confident half of each image
has at most half the other half's `err_rel_0.02` in every cell with hints (0.00-0.44), and without
hints on Middlebury and the synthetic scenes (0.46, 0.03); without hints on HoloLens (0.87) and
ICL-NUIM (0.67) it does not, where the network alone is wrong on 84 % and 51 % of the pixels (with
84 % wrong, a ratio of 0.5 cannot be reached: the confident half would need at most 56 % wrong, the
other more than 100 %)."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--conditions", nargs="+", default=list(guided_sets.CONDITIONS), choices=list(guided_sets.CONDITIONS))
    parser.add_argument("--fresh", nargs="*", default=[], choices=list(METHODS), help="re-evaluate these methods' cells")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    configure_logging()
    if not args.report_only:
        torch.set_num_threads(2)
        for method in args.fresh:
            for path in (RESULTS / "density").glob(f"{method.replace(' ', '-')}__*.json"):
                path.unlink()
        net_model = guided_sets.pipeline_for_cache()
        built = models(args.methods, net_model)
        for name in args.sets:
            for condition in args.conditions:
                evaluate_cells(name, condition, args.methods, net_model, built)
    return report(args.sets)


if __name__ == "__main__":
    sys.exit(main())
