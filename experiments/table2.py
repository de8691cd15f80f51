"""Paper Table 2 at CPU scale: a guided depth-completion network fed with the same hints as the
guided MVS networks.

Rows (``runner.synth_row`` protocol: synthetic train split, Adam 1e-3, batch 1):

- ``t2-guidenet-g``: the GuideNet-style network (:mod:`mvg.models.guidenet`) with the reference
  view's own 3 % hints and its image (the usual depth-completion setting);
- ``t2-guidenet-fmvg``: the same network with the filtered multi-view hints (fmvg), the exact
  input the guided MVS networks get, plus the reference image;
- ``t2-guidenet-prior-{g,fmvg}``: the same network with ``output=prior``: a bounded relative
  residual over a dense fill of the hints (:func:`mvg.fills.plane_fill`), which starts
  as that fill (the zero-initialised residual);
- ``t2-guidenet-prior-l1-{g,fmvg}``: the same with ``depth_loss=log_l1`` (L1 on the log depth
  instead of smooth L1 on the depth);
- ``t2-interp-{g,mvg,fmvg}``: no network: the hints linearly interpolated over their Delaunay
  triangulation (nearest hint outside it), the floor any completion network must beat
  (:func:`mvg.fills.interpolate_hints`, ``mvg eval --baseline interpolation``);
- ``t2-prior-{g,mvg,fmvg}``: no network: ``plane_fill`` alone (what the prior rows start from;
  :func:`mvg.fills.plane_fill_map`, ``mvg eval --baseline prior``);
- for comparison, Table 1's ``t1-mvsnet-fmvg`` and Table 4's ``t4-cas_mvsnet-fmvg`` (run those
  scripts first; their rows are read from the cache).

- with ``--longer N [M ...]``: ``t2-guidenet-{,prior-,prior-l1-}{g,fmvg}-N``, the same runs
  continued exactly to N steps (then from there to M...; GuideNet is the cheapest network to
  train, about 0.3 s per step).
- with ``--rows NAME ...``: train and evaluate only the GuideNet rows named (e.g. one per process,
  to train two rows in parallel); the table always lists every row with a cached result.

    python experiments/table2.py [--iters 600] [--longer 1500 4500] [--rows NAME ...] [--report-only]
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from runner import HOLOLENS, RESULTS, Row, configure_logging, evaluate, experiment_parser, hololens, hololens_test, publish
from runner import synth_data, synth_row, synth_test, train

from mvg.fills import interpolate_hints, plane_fill_map
from mvg.config import DataConfig

TESTS = ("synth-test", "hololens-test")
COMPARED = ("t1-mvsnet-fmvg", "t4-cas_mvsnet-fmvg")


#: The no-network rows: ``t2-<name>-<guidance>`` fills the hints with the function.
FILLS = {"interp": interpolate_hints, "prior": plane_fill_map}


def interpolation_row(name: str, data: DataConfig, fill: str = "interp") -> dict:
    """Depth metrics of the :data:`FILLS` function ``fill`` on every sample of ``data`` (cached like
    an evaluation, as row ``t2-<fill>-<guidance>``)."""
    from mvg.evaluate import DepthMetrics
    from mvg.fsutil import atomic_write_text
    from mvg.data.datasets import build_dataset

    path = RESULTS / f"t2-{fill}-{data.guidance}__{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    dataset = build_dataset(data)
    metrics = DepthMetrics()
    for index in range(len(dataset)):
        sample = dataset[index]
        hints = sample["hints"][0].numpy()
        metrics.update(FILLS[fill](hints), sample["depth"].numpy() * sample["mask"].numpy(), hints)
    result = {**metrics.compute(), "images": len(dataset)}
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
    return result


def interpolation_tests(guidance: str = "fmvg") -> dict[str, DataConfig]:
    """The data of ``synth-test`` and ``hololens-test`` with ``guidance`` hints at 3 %, as ``mvg eval`` builds them."""
    holo = {**hololens("test"), "height": 128, "width": 192}
    return {
        "synth-test": DataConfig(root=synth_data(), guidance=guidance, num_views=5, split="test", seed=0),
        "hololens-test": DataConfig(
            root=str(HOLOLENS), layout="rgbd", guidance=guidance, num_views=4, seed=0, poses="world_from_cam", options=holo
        ),
    }


def rows(iters: int, longer: Sequence[int] = ()) -> list[Row]:
    """The GuideNet rows, and each of them continued to every step count of ``longer`` above
    ``iters`` (in increasing order, each run continuing the one before)."""
    out = []
    prior = ("--set", "model.options.output=prior")
    variants = {"": (), "prior-": prior, "prior-l1-": (*prior, "--set", "model.options.depth_loss=log_l1")}
    for variant, extra in variants.items():
        for guidance in ("g", "fmvg"):
            name = f"t2-guidenet-{variant}{guidance}"
            row = synth_row(name, "guidenet", guidance, iters, *extra)
            out.append(row)
            for steps in sorted(n for n in set(longer) if n > iters):
                row = row.continued(steps, f"{name}-{steps}")
                out.append(row)
    return out


def report(iters: int, longer: Sequence[int] = ()) -> int:
    fills = [f"t2-{fill}-{guidance}" for fill in FILLS for guidance in ("g", "mvg", "fmvg")]
    names = [*fills, *(row.name for row in rows(iters, longer)), *COMPARED]
    return publish("Table 2: guided depth completion vs guided MVS (synthetic training)", names, TESTS)


def main(argv: list[str] | None = None) -> int:
    parser = experiment_parser(__doc__, 600)
    parser.add_argument("--longer", type=int, nargs="+", default=[],
                        help="also continue the GuideNet rows to these step counts (each from the one before)")
    parser.add_argument("--rows", nargs="+", default=None, metavar="NAME",
                        help="train and evaluate only these GuideNet rows (default: all)")
    args = parser.parse_args(argv)
    configure_logging()
    if args.report_only:
        return report(args.iters, args.longer)
    selected = rows(args.iters, args.longer)
    if args.rows is not None:
        unknown = sorted(set(args.rows) - {row.name for row in selected})
        if unknown:
            parser.error(f"--rows: unknown rows {unknown}; expected some of {[row.name for row in selected]}")
        selected = [row for row in selected if row.name in args.rows]
    for row in selected:
        train(row)
        evaluate(row, synth_test())
        evaluate(row, hololens_test())
    for fill in FILLS:
        for guidance in ("g", "mvg", "fmvg"):
            for name, data in interpolation_tests(guidance).items():
                interpolation_row(name, data, fill)
    return report(args.iters, args.longer)


if __name__ == "__main__":
    sys.exit(main())
