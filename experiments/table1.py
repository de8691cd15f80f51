"""Paper Table 1 at CPU scale: MVSNet unguided, -g, -mvg, -fmvg, and our variants.

Rows (each trained with the protocol of ``runner.synth_row``: synthetic train split, 5 views,
Adam 1e-3, batch 1, the same number of steps):

- ``t1-mvsnet-none``: unguided;
- ``t1-mvsnet-{g,mvg,fmvg}``: hints at 3 % density: the reference's own (g), every view's
  aggregated into the reference (mvg), and those passed through the occlusion filter (fmvg);
- ``t1-mvsnet-g-dense``: g at the density that mvg reaches (measured on the training scenes,
  cached in ``experiments/results/t1-mvg-density.json``), to separate "more hints" from
  "hints from other views";
- ``t1-mvsnet-mvg-ref`` and ``t1-mvsnet-fmvg-ref``: the same with the authors' implementation's
  aggregation (border clamping, last writer wins, sources overwrite the reference) and filter
  (``hint_compat="reference"``).

Each row is tested on the synthetic test scenes and, without fine-tuning, on the HoloLens test
part, with the hints it was trained with.

    python experiments/table1.py [--iters 600] [--rows none g ...] [--report-only]
"""

from __future__ import annotations

import json
import sys

from runner import RESULTS, Row, configure_logging, evaluate, experiment_parser, hololens_test, publish
from runner import synth_data, synth_row, synth_test, train

MODEL = "mvsnet"
ROW_KEYS = ("none", "g", "mvg", "fmvg", "g-dense", "mvg-ref", "fmvg-ref")
TESTS = ("synth-test", "hololens-test")


def mvg_density(root: str, samples: int = 32) -> float:
    """Mean fraction of valid ground-truth pixels that carry an (unfiltered) mvg hint at 3 %,
    over ``samples`` evenly spaced training samples (cached in experiments/results)."""
    path = RESULTS / "t1-mvg-density.json"
    if path.is_file():
        return float(json.loads(path.read_text())["density"])
    from mvg.data import MVSDataset
    from mvg.fsutil import atomic_write_text

    ds = MVSDataset(root, split="train", guidance="mvg", density=0.03, num_views=5, fixed_hints=True)
    step = max(1, len(ds) // samples)
    fractions = []
    for index in range(0, len(ds), step):
        sample = ds[index]
        on = (sample["hints"][0] > 0) & sample["mask"]
        fractions.append(on.sum().item() / max(1, sample["mask"].sum().item()))
    density = round(sum(fractions) / len(fractions), 4)
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"density": density, "samples": len(fractions)}) + "\n")
    return density


def row_spec(key: str, iters: int, root: str) -> tuple[Row, tuple[str, ...]]:
    """The training row of ``key`` and the extra evaluation arguments its hints need."""
    name = f"t1-{MODEL}-{key}"
    if key == "g-dense":  # tested at that density too (the HoloLens test's default is 3 %)
        density = mvg_density(root)
        return synth_row(name, MODEL, "g", iters, density=density), ("--density", f"{density:g}")
    if key.endswith("-ref"):
        compat = ("--set", "data.options.hint_compat=reference")
        return synth_row(name, MODEL, key[: -len("-ref")], iters, *compat), ("--data-option", "hint_compat=reference")
    return synth_row(name, MODEL, key, iters), ()


def report() -> int:
    names = [f"t1-{MODEL}-{key}" for key in ROW_KEYS]
    return publish("Table 1: MVSNet ablation of the guidance (synthetic training)", names, TESTS)


def main(argv: list[str] | None = None) -> int:
    parser = experiment_parser(__doc__, 600)
    parser.add_argument("--rows", nargs="+", default=list(ROW_KEYS), choices=ROW_KEYS)
    args = parser.parse_args(argv)
    configure_logging()
    if args.report_only:
        return report()
    root = synth_data()
    for key in args.rows:
        row, eval_extra = row_spec(key, args.iters, root)
        train(row)
        evaluate(row, synth_test(*eval_extra))
        evaluate(row, hololens_test(*eval_extra))
    return report()


if __name__ == "__main__":
    sys.exit(main())
