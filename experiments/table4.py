"""Paper Table 4/5b at CPU scale: networks unguided vs -fmvg, trained on synthetic scenes.

Protocol (the same for every row):

1. ``mvg synth`` scenes at 128x160 (our stand-in for BlendedMVG; generated once into
   ``$MVG_RUNS/data/synth128``), 5 views, 3 % hints, Adam with a constant learning rate of 1e-3.
2. Test on the HoloLens frames of ../shared/data without fine-tuning (sensor depth as ground truth,
   hints sampled from it; the paper's DTU-generalisation protocol): the last 40 % of the sequence,
   resized to 128x192, keyframe lists with 3 sources.
3. Fine-tune on the first 60 % of the sequence and test again on the same last 40 % (Table 5b).

Usage::

    python experiments/table4.py [--models cas_mvsnet ...] [--iters 1500] [--finetune-iters 300]

MVSNet's Table 4 rows are Table 1's ``t1-mvsnet-{none,fmvg}`` (the same protocol, so the same
runs); its Table 5b rows fine-tune those.

Rows are resumable (see experiments/runner.py). The CAS-MVSNet rows feed the shipped checkpoints
``checkpoints/cas_mvsnet-{none,fmvg}.pt`` (fine-tuned).
"""

from __future__ import annotations

import sys

from runner import METRICS, REPO, RESULTS, Row, configure_logging, evaluate, experiment_parser, export_weights
from runner import hololens_args
from runner import hololens_test, markdown_table, mean_cloud_metrics, split_scenes, synth_data, synth_row, synth_test
from runner import train, write_results_section


#: Networks whose Table 4 rows are another table's runs of the same protocol: model -> row prefix.
SHARED_ROWS = {"mvsnet": "t1"}


def base_name(model: str, guidance: str) -> str:
    """The name of ``model``'s Table 4 row trained with ``guidance``."""
    return f"{SHARED_ROWS.get(model, 't4')}-{model}-{guidance}"


def rows(model: str, guidances: list[str], iters: int, finetune_iters: int) -> list[Row]:
    out = []
    for guidance in guidances:
        base = synth_row(base_name(model, guidance), model, guidance, iters)
        tune = Row(
            f"t5b-{model}-{guidance}",
            ("--model", model, "--guidance", guidance, *hololens_args("finetune", command="train"), "--views", "4",
             "--density", "0.03", "--lr", "1e-3", "--workers", "1", "--checkpoint-every", "100", "--log-every", "25",
             "--set", "data.options.height=128", "--set", "data.options.width=192"),
            finetune_iters,
            init=base.name,
        )  # fmt: skip
        out += [base, tune]
    return out


def report() -> int:
    """Print the table of every cached Table 4/5b result and write it to docs/RESULTS.md."""
    import json

    table = []
    # t2-interp-fmvg: the fmvg hints interpolated, no network (experiments/table2.py), the floor.
    paths = sorted(RESULTS.glob("t2-interp-fmvg__*.json"))
    shared = [base_name(m, g) for m in SHARED_ROWS for g in ("none", "fmvg")]
    paths += sorted(p for name in shared for p in RESULTS.glob(f"{name}__*-test.json"))
    for path in paths + sorted(RESULTS.glob("t4-*__*.json")) + sorted(RESULTS.glob("t5b-*__*.json")):
        row, test = path.stem.split("__")
        metrics = json.loads(path.read_text())
        table.append([row, test, metrics["images"], *(metrics[m] for m in METRICS)])
    if not table:
        print("no results yet")
        return 1
    body = markdown_table(["row", "test", "images", *METRICS], table)
    clouds = sorted((RESULTS / "clouds").glob("t4-*__*.json")) if (RESULTS / "clouds").is_dir() else []
    clouds += [p for name in shared for p in sorted((RESULTS / "clouds").glob(f"{name}__*.json"))]
    names = sorted({path.stem.split("__")[0] for path in clouds})
    if names:
        scenes = split_scenes(synth_data(), "test")
        cloud_rows = [[name, *mean_cloud_metrics(Row(name, (), 0), scenes).values()] for name in names]
        body += "\n\nFused point clouds of the synthetic test scenes (`mvg reconstruct --json`, hints as trained), "
        body += "mean over scenes; accuracy/completeness in metres, F-score at 1 % of the scene size:\n\n"
        body += markdown_table(["row", "scenes", "accuracy", "completeness", "fscore"], cloud_rows)
    print(body)
    write_results_section("Table 4 / 5b: unguided vs fmvg, synthetic training, HoloLens test", body)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = experiment_parser(__doc__, 1500)
    parser.add_argument("--models", nargs="+", default=["cas_mvsnet"])
    parser.add_argument("--finetune-iters", type=int, default=300)
    parser.add_argument("--guidance", nargs="+", default=["none", "fmvg"], help="rows to run (one process each)")
    parser.add_argument("--train-only", action="store_true")
    args = parser.parse_args(argv)
    configure_logging()
    if args.report_only:
        return report()
    test = hololens_test()
    for model in args.models:
        for row in rows(model, args.guidance, args.iters, args.finetune_iters):
            train(row)
            if args.train_only:
                continue
            tests = [test] if row.name.startswith("t5b") else [synth_test(), test]
            for t in tests:
                evaluate(row, t)
            if not row.name.startswith("t5b"):
                mean_cloud_metrics(row, split_scenes(synth_data(), "test"))
        if model == "cas_mvsnet" and not args.train_only:
            for guidance in args.guidance:
                export_weights(Row(f"t5b-{model}-{guidance}", (), 0), REPO / "checkpoints" / f"{model}-{guidance}.pt")
    return report()


if __name__ == "__main__":
    sys.exit(main())
