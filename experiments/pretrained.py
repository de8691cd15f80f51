"""The upstream DTU-trained PatchmatchNet in mvg, and guided PatchmatchNets fine-tuned from it.

Rows:

- ``pt-patchmatchnet-dtu``: ``mvg/checkpoints/patchmatchnet-dtu.pt``, the upstream weights converted by
  ``mvg import-weights --format patchmatchnet`` (unguided, not trained here);
- ``pt-patchmatchnet-fmvg-synth`` -> ``pt-patchmatchnet-fmvg``: initialised from it, guided with
  3 % fmvg hints, fine-tuned on the synthetic scenes at 256x320 and then on the first 60 % of the
  HoloLens sequence at its native 352x512 (Adam 1e-4, batch 1, 4 or 5 views);
- ``pt-patchmatchnet-rand-synth`` -> ``pt-patchmatchnet-rand``: the same with a random hint
  condition per sample (``hint_augment``): no hints with probability 0.25, otherwise a density
  log-uniform in [0.1 %, 10 %], so it must stay a good unguided network;
- ``old-patchmatchnet-{none,fmvg}``: the shipped ``checkpoints/patchmatchnet-{none,fmvg}.pt``
  (trained from scratch at 128x160 / 128x192), for comparison;
- ``interpolation``: no network, the same fmvg hints linearly interpolated
  (``mvg eval --baseline interpolation``).

Tests: the last 40 % of the HoloLens sequence at its native 352x512, 4 views, fmvg hints at
0 %, 0.5 %, 3 % and 10 % (seed 0); the synthetic 256x320 test scenes at 3 % and 0 %.

    python experiments/pretrained.py [--synth-iters 80] [--hololens-iters 100] [--rows fmvg rand]
    python experiments/pretrained.py --report-only
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from runner import METRICS, REPO, RESULTS, RUNS, Row, _mvg, configure_logging, evaluate, hololens_args
from runner import markdown_table, synth_scenes, train, write_results_section

DTU = "pt-patchmatchnet-dtu"
UPSTREAM = REPO.parent / "shared" / "upstream" / "patchmatchnet" / "params_000007.ckpt"
#: Per-sample hint conditions of the ``rand`` rows (mvg.data.sample.HintAugment).
AUGMENT = "{density: [0.001, 0.1], empty: 0.25}"
#: name -> training hint arguments.
VARIANTS = {"fmvg": ("--density", "0.03"), "rand": ("--set", f"data.options.hint_augment={AUGMENT}")}
#: HoloLens test conditions: name -> density.
DENSITIES = {"d0": 0.0, "d0.005": 0.005, "d0.03": 0.03, "d0.1": 0.1}
COMMON = ("--lr", "1e-4", "--workers", "1", "--checkpoint-every", "25", "--log-every", "10", "--batch-size", "1")


def synth256() -> str:
    """32 synthetic scenes of 6 views at 256x320 (seed 2027), generated once: 26 train / 3 val / 3 test."""
    return synth_scenes("synth256", scenes=32, views=6, height=256, width=320, seed=2027)


def hololens_native(part: str) -> tuple[str, ...]:
    """A part of the HoloLens sequence at its native size (540x360 centre-cropped to 512x352), 3 sources."""
    return (*hololens_args(part), "--views", "4")


def imported_dtu() -> Path:
    """``$MVG_RUNS/pt-patchmatchnet-dtu/last.pt``: the upstream checkpoint converted."""
    last = RUNS / DTU / "last.pt"
    if not last.is_file():
        if not UPSTREAM.is_file():
            raise FileNotFoundError(f"{UPSTREAM}: the upstream PatchmatchNet checkpoint is needed")
        last.parent.mkdir(parents=True, exist_ok=True)
        _mvg(["import-weights", "--format", "patchmatchnet", "--ckpt", str(UPSTREAM), "--out", str(last)], 2)
    return last


def rows(variant: str, synth_iters: int, hololens_iters: int) -> list[Row]:
    hints = VARIANTS[variant]
    synth = Row(
        f"pt-patchmatchnet-{variant}-synth",
        ("--model", "patchmatchnet", "--guidance", "fmvg", "--data", synth256(), "--split", "train", "--views", "5",
         *hints, *COMMON),
        synth_iters,
        init=DTU,
        threads=1,
    )  # fmt: skip
    tune = Row(
        f"pt-patchmatchnet-{variant}",
        ("--model", "patchmatchnet", "--guidance", "fmvg", *hololens_args("finetune", command="train"), "--views", "4",
         *hints, *COMMON),
        hololens_iters,
        init=synth.name,
        threads=1,
    )  # fmt: skip
    return [synth, tune]


def evaluate_all(name: str, *, threads: int) -> None:
    """Every test of row ``name`` (a trained row, or ``interpolation``); an unguided network only
    without hints (it would ignore them)."""
    unguided = name in UNGUIDED
    for cond, density in DENSITIES.items():
        if unguided and density > 0:
            continue
        args = (*hololens_native("test"), "--guidance", "fmvg", "--density", f"{density:g}", "--seed", "0")
        _one(name, f"hololens352-{cond}", args, threads)
    for cond, density in (("d0", 0.0), ("d0.03", 0.03)):
        if unguided and density > 0:
            continue
        args = ("--data", synth256(), "--split", "test", "--views", "5", "--guidance", "fmvg",
                "--density", f"{density:g}", "--seed", "0")  # fmt: skip
        _one(name, f"synth256-{cond}", args, threads)


def _one(name: str, test: str, args: tuple[str, ...], threads: int) -> None:
    result = RESULTS / f"{name}__{test}.json"
    if name == "interpolation":
        if "--density" in args and args[args.index("--density") + 1] == "0":
            return  # no hints, nothing to interpolate
        if not result.is_file():
            _mvg(["eval", "--baseline", "interpolation", *args, "--json", str(result)], threads)
        return
    from runner import Test

    evaluate(Row(name, (), 0), Test(test, args), threads=threads)


def link_shipped() -> list[str]:
    """``old-patchmatchnet-*`` rows pointing at the shipped checkpoints."""
    names = []
    for guidance in ("none", "fmvg"):
        name = f"old-patchmatchnet-{guidance}"
        last = RUNS / name / "last.pt"
        if not last.exists():
            last.parent.mkdir(parents=True, exist_ok=True)
            last.symlink_to(REPO / "checkpoints" / f"patchmatchnet-{guidance}.pt")
        names.append(name)
    return names


#: The rows of unguided networks.
UNGUIDED = (DTU, "old-patchmatchnet-none")
ORDER = ("interpolation", DTU, "pt-patchmatchnet-fmvg", "pt-patchmatchnet-rand", "old-patchmatchnet-none",
         "old-patchmatchnet-fmvg", "pt-patchmatchnet-fmvg-synth", "pt-patchmatchnet-rand-synth")  # fmt: skip


#: What the numbers say (rewrite when the rows change).
NOTE = """\
HoloLens test part at its native 352x512 (25 keyframes, 3 sources), fmvg hints, seed 0;
synthetic: the 256x320 test scenes (18 images). The upstream DTU-trained PatchmatchNet, imported
(`mvg/checkpoints/patchmatchnet-dtu.pt`), is the best unguided network the project has: 0.840 on
HoloLens against 0.902 for our `patchmatchnet-none.pt`, and 0.184 against 0.919 on the synthetic
scenes. Fine-tuned from it with guidance (80 synthetic + 100 HoloLens steps, Adam 1e-4;
`checkpoints/patchmatchnet-fmvg-dtu.pt`, `-robust.pt`), 3 % fmvg hints: 0.468 / 0.503 on HoloLens,
0.157 / 0.158 synthetic. That is a clear guidance gain over the same network unguided, but on
HoloLens it is behind our from-scratch `patchmatchnet-fmvg.pt` (0.411, trained 600 + 200 steps)
and far behind interpolation of the same hints (0.055; 0.059 synthetic). PatchmatchNet gains least
from guidance (the paper's own finding: only the first iteration's similarity is modulated) and 100
real-data steps are few. DTU scan 24 guided by its own SfM points: `docs/images/scan24_compare.png`
(`python experiments/scan24_sfm.py --compare ...`, see its docstring). Regenerate:
`python experiments/pretrained.py --synth-iters 80 --hololens-iters 100`."""


def report() -> int:
    table = []
    for name in ORDER:
        for path in sorted(RESULTS.glob(f"{name}__*352-*.json")) + sorted(RESULTS.glob(f"{name}__synth256-*.json")):
            values = json.loads(path.read_text())
            table.append([name, path.stem.split("__")[1], values["images"], *(values[m] for m in METRICS)])
    if not table:
        print("no results yet")
        return 1
    body = markdown_table(["row", "test", "images", *METRICS], table) + f"\n\n{NOTE}"
    print(body)
    write_results_section("Upstream weights: PatchmatchNet from DTU, fine-tuned with guidance", body)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synth-iters", type=int, default=80)
    parser.add_argument("--hololens-iters", type=int, default=100)
    parser.add_argument("--rows", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--train-only", action="store_true")
    parser.add_argument("--eval-only", action="store_true", help="evaluate the rows that exist, train nothing")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    configure_logging()
    if args.report_only:
        return report()
    imported_dtu()
    names = ["interpolation", DTU, *link_shipped()]
    for variant in args.rows:
        for row in rows(variant, args.synth_iters, args.hololens_iters):
            if not args.eval_only:
                train(row)
        names.append(f"pt-patchmatchnet-{variant}")
    if not args.train_only:
        for name in names:
            if name == "interpolation" or (RUNS / name / "last.pt").exists():
                evaluate_all(name, threads=2)
    return report()


if __name__ == "__main__":
    sys.exit(main())
