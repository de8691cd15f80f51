"""Paper Table 3 at CPU scale: CAS-MVSNet-fmvg guided at stage 1, 2, 3 or all, and nearest vs
sparse-aware hint downsampling.

Rows (``runner.synth_row`` protocol, fmvg hints at 3 %, the same steps for every row), each
initialised from Table 4's unguided ``t4-cas_mvsnet-none`` and trained guided from there (a
guided fine-tuning of a pre-trained network; training five CAS-MVSNets from scratch does not fit
the 2-core budget):
``t3-cas_mvsnet-s1``, ``-s2``, ``-s3`` (only that stage's cost volume is modulated; 1 = the
coarsest, 1/4 resolution), ``-all`` (every stage), and ``-all-nearest`` (every stage, hints brought
to a stage's resolution by plain nearest subsampling, as the authors' code, instead of the nearest
valid hint of each block). Tested on the synthetic test scenes and on the HoloLens test part.

    python experiments/table3.py [--iters 150] [--rows s1 s2 ...] [--report-only]

(run ``experiments/table4.py`` first: it trains the unguided initialisation).
"""

from __future__ import annotations

import dataclasses
import sys

from runner import Row, configure_logging, evaluate, experiment_parser, hololens_test, publish
from runner import synth_row, synth_test, train

MODEL = "cas_mvsnet"
#: In the order they are trained (the most informative comparisons first).
ROWS = {
    "all": ("--stages", "all"),
    "s1": ("--stages", "1"),
    "s3": ("--stages", "3"),
    "all-nearest": ("--stages", "all", "--downsample", "nearest"),
    "s2": ("--stages", "2"),
}
TESTS = ("synth-test", "hololens-test")


INIT = f"t4-{MODEL}-none"


def row(key: str, iters: int) -> Row:
    return dataclasses.replace(synth_row(f"t3-{MODEL}-{key}", MODEL, "fmvg", iters, *ROWS[key]), init=INIT)


def report() -> int:
    return publish("Table 3: CAS-MVSNet-fmvg, guided stages and hint downsampling", [f"t3-{MODEL}-{key}" for key in ROWS], TESTS)


def main(argv: list[str] | None = None) -> int:
    parser = experiment_parser(__doc__, 150)
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--train-only", action="store_true")
    args = parser.parse_args(argv)
    configure_logging()
    if args.report_only:
        return report()
    for key in args.rows:
        trained = row(key, args.iters)
        train(trained)
        if not args.train_only:
            evaluate(trained, synth_test())
            evaluate(trained, hololens_test())
    return report()


if __name__ == "__main__":
    sys.exit(main())
