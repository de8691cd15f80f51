"""Paper Table 2 at CPU scale: a guided depth-completion network fed with the same hints as the
guided MVS networks.

Rows (``runner.synth_row`` protocol: synthetic train split, Adam 1e-3, batch 1):

- ``t2-guidenet-g``: the GuideNet-style network (:mod:`mvg.models.guidenet`) with the reference
  view's own 3 % hints and its image (the usual depth-completion setting);
- ``t2-guidenet-fmvg``: the same network with the filtered multi-view hints (fmvg), the exact
  input the guided MVS networks get, plus the reference image;
- for comparison, Table 1's ``t1-mvsnet-fmvg`` and Table 4's ``t4-cas_mvsnet-fmvg`` (run those
  scripts first; their rows are read from the cache).

    python experiments/table2.py [--iters 600] [--report-only]
"""

from __future__ import annotations

import sys

from runner import configure_logging, evaluate, experiment_parser, hololens_parts, hololens_test, publish, synth_row
from runner import synth_test, train

TESTS = ("synth-test", "hololens-test")
COMPARED = ("t1-mvsnet-fmvg", "t4-cas_mvsnet-fmvg")


def report() -> int:
    names = ["t2-guidenet-g", "t2-guidenet-fmvg", *COMPARED]
    return publish("Table 2: guided depth completion vs guided MVS (synthetic training)", names, TESTS)


def main(argv: list[str] | None = None) -> int:
    args = experiment_parser(__doc__, 600).parse_args(argv)
    configure_logging()
    if args.report_only:
        return report()
    _, test_root = hololens_parts(0.6)
    for guidance in ("g", "fmvg"):
        row = synth_row(f"t2-guidenet-{guidance}", "guidenet", guidance, args.iters)
        train(row)
        evaluate(row, synth_test())
        evaluate(row, hololens_test(test_root))
    return report()


if __name__ == "__main__":
    sys.exit(main())
