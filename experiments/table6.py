"""Paper Table 6 at CPU scale, and the paper's stated limitation: guidance at test-time hint
densities, noise and outliers other than the training ones, and a model that survives them.

Models (MVSNet, the protocol of ``runner.synth_row``, the same steps as Table 1):

- ``t1-mvsnet-none``: unguided (Table 1's row);
- ``t1-mvsnet-fmvg``: fmvg trained at a fixed 3 % (Table 1's row);
- ``t6-mvsnet-fmvg-robust``: fmvg trained with per-sample random hints (``hint_augment``): no
  hints at all with probability ``empty``, otherwise a density log-uniform in ``density``, relative
  noise uniform in ``noise`` and an outlier fraction uniform in ``outliers``;
- ``t6-mvsnet-fmvg-robust-warm`` (with ``--longer``): the unguided model's ``iters`` steps
  continued for ``longer - iters`` steps with fmvg hints under ``AUGMENT_WARM`` (a larger share of
  samples without hints), so that it keeps what the unguided model learned; ``longer`` steps in
  all, compared with the ``longer``-step unguided and fixed-density models;
- ``t6-mvsnet-fmvg-adapter`` (with ``--longer``): the ``longer``-step unguided model, frozen
  (``train.freeze``), plus a :class:`~mvg.models.hintbranch.HintBranch` trained for
  ``longer - iters`` steps with fmvg hints under ``AUGMENT_ADAPTER``. Without hints it *is* the
  unguided model (the branch adds exactly zero and the modulation factor is exactly one);
  ``--adapter-longer N`` also continues it exactly to N branch steps.
- ``t6-mvsnet-fmvg-copy`` (with ``--longer``): the same frozen unguided model with a trainable copy
  of its regulariser (``guided_regularizer``: ``R(V) + R'(V_g) - R'(V)``, starting as a copy of
  ``R``) trained for ``longer - iters`` steps under ``AUGMENT_ADAPTER``; also exactly the unguided
  model without hints, with the regulariser's full capacity for the hints; ``--copy-longer N``
  continues it exactly to N steps.
- ``t6-mvsnet-fmvg-copy-features`` (with ``--longer``): the same with a trainable copy of the
  feature network too (``guided_features``: ``R(V) + R'(V'_g) - R'(V')``, ``V'`` from the copied
  features).
- ``t6-mvsnet-fmvg-copy-fixed`` (with ``--longer``): the guided-regulariser row trained at the fixed
  3 % without augmentation, to separate what the augmentation costs at 3 % from the design.
- ``t6-mvsnet-fallback`` (with ``--longer``): no training, ``mvg fallback`` of the ``longer``-step
  fixed-density and unguided models (:mod:`mvg.models.fallback`): each sample goes to the guided
  model when it has a hint, else to the unguided one, so it is each of them to the bit where it
  applies.
- with ``--noisy N``: ``t6-mvsnet-fmvg-noisy``, the ``longer``-step fixed-density model trained
  ``N`` more steps at its 3 % with noise and outliers (``AUGMENT_NOISY``, a new optimiser),
  its controls ``t6-mvsnet-fmvg-<longer + N>`` (the same model continued exactly at clean 3 %) and
  ``t6-mvsnet-fmvg-restart`` (restarted like it, a new optimiser, at clean 3 %), and
  ``t6-mvsnet-fallback-noisy``, the fallback with the noisy model for the hinted samples.

Each is tested on the synthetic test scenes with fmvg hints at densities 0, 0.5, 1, 3 and 10 %,
with 1 % and 3 % relative noise, and with 5 % outliers (at 3 %). The goal:
with no hints the robust model within 5 % of the unguided one, at 3 % at least as good as the
fixed-density model.

    python experiments/table6.py [--iters 600] [--longer 900] [--adapter-longer 600]
        [--copy-longer 900] [--noisy 300] [--noisy-seeds 3] [--report-only]
"""

from __future__ import annotations

import dataclasses
import json
import sys

from runner import RESULTS, Row, configure_logging, evaluate, experiment_parser, hololens_test, publish
from runner import synth_row, synth_test, train

MODEL = "mvsnet"
#: Training hint conditions of the robust model (see mvg.data.sample.HintAugment).
AUGMENT = "{density: [0.005, 0.1], empty: 0.2, noise: [0.0, 0.03], outliers: [0.0, 0.05]}"
#: The same for the warm-started robust model, with more samples without hints.
AUGMENT_WARM = "{density: [0.005, 0.1], empty: 0.3, noise: [0.0, 0.03], outliers: [0.0, 0.05]}"
#: The same for the hint branch (samples without hints would teach it nothing).
AUGMENT_ADAPTER = "{density: [0.005, 0.1], noise: [0.0, 0.03], outliers: [0.0, 0.05]}"
#: The fixed-density model continued with sensor-like noise and outliers at its own 3 % (``--noisy``).
AUGMENT_NOISY = "{noise: [0.0, 0.03], outliers: [0.0, 0.05]}"
#: Test conditions: name -> extra ``mvg eval`` arguments (fmvg hints, seed 0).
CONDITIONS = {
    "d0": ("--density", "0"),
    "d0.005": ("--density", "0.005"),
    "d0.01": ("--density", "0.01"),
    "d0.03": ("--density", "0.03"),
    "d0.1": ("--density", "0.1"),
    "d0.03-noise0.01": ("--density", "0.03", "--data-option", "hint_noise=0.01"),
    "d0.03-noise0.03": ("--density", "0.03", "--data-option", "hint_noise=0.03"),
    "d0.03-outliers0.05": ("--density", "0.03", "--data-option", "hint_outliers=0.05"),
}


def rows(
    iters: int, longer: int = 0, adapter_longer: int = 0, copy_longer: int = 0, noisy: int = 0, noisy_seeds: int = 1
) -> list[Row]:
    """The three models; with ``longer`` > ``iters`` also each of them continued to ``longer`` steps
    (rows ``t6-<model>-<longer>``, the same runs resumed exactly, in their own folders), and the
    rows named in the module docs; with ``noisy`` also the ``longer``-step fixed-density model
    continued ``noisy`` steps under ``AUGMENT_NOISY`` and its controls, with ``noisy_seeds`` seeds."""
    base = [
        synth_row(f"t1-{MODEL}-none", MODEL, "none", iters),
        synth_row(f"t1-{MODEL}-fmvg", MODEL, "fmvg", iters),
        synth_row(f"t6-{MODEL}-fmvg-robust", MODEL, "fmvg", iters, "--set", f"data.options.hint_augment={AUGMENT}"),
    ]
    if longer <= iters:
        return base
    continued = [row.continued(longer, f"t6-{row.name.split('-', 1)[1]}-{longer}") for row in base]
    warm = synth_row(f"t6-{MODEL}-fmvg-robust-warm", MODEL, "fmvg", longer - iters,
                     "--set", f"data.options.hint_augment={AUGMENT_WARM}")
    adapter = synth_row(f"t6-{MODEL}-fmvg-adapter", MODEL, "fmvg", longer - iters,
                        "--set", f"data.options.hint_augment={AUGMENT_ADAPTER}", "--set", "model.options.hint_branch=8",
                        "--set", "train.freeze=[feature, regularizer]")
    adapter = dataclasses.replace(adapter, init=continued[0].name)
    extra = [adapter.continued(adapter_longer)] if adapter_longer > adapter.iters else []
    copy_args = ("--set", "model.options.guided_regularizer=true", "--set", "train.freeze=[feature, regularizer]")
    copy = synth_row(f"t6-{MODEL}-fmvg-copy", MODEL, "fmvg", longer - iters,
                     "--set", f"data.options.hint_augment={AUGMENT_ADAPTER}", *copy_args)
    copy = dataclasses.replace(copy, init=continued[0].name)
    # The same at the fixed training density (no augmentation): what the augmentation costs at 3 %.
    copy_fixed = synth_row(f"{copy.name}-fixed", MODEL, "fmvg", longer - iters, *copy_args)
    copy_fixed = dataclasses.replace(copy_fixed, init=continued[0].name)
    copy_features = dataclasses.replace(
        copy, name=f"{copy.name}-features",
        train_args=(*copy.train_args, "--set", "model.options.guided_features=true"),
    )  # fmt: skip
    extra += [copy] + ([copy.continued(copy_longer)] if copy_longer > copy.iters else [])
    extra += [copy_features, copy_fixed]
    if noisy:
        fixed, stem = continued[1], f"t6-{MODEL}-fmvg"
        noisy_row = synth_row(f"{stem}-noisy", MODEL, "fmvg", noisy, "--set", f"data.options.hint_augment={AUGMENT_NOISY}")
        # Controls: the same model continued exactly, and restarted like the noisy row (a new
        # optimiser) at its clean 3 %.
        clean_row = synth_row(f"{stem}-restart", MODEL, "fmvg", noisy)
        pair = [dataclasses.replace(row, init=fixed.name) for row in (noisy_row, clean_row)]
        # More seeds of the pair (data order and training hints): the differences are small.
        seeds = [
            dataclasses.replace(row, name=f"{row.name}-seed{seed}",
                                train_args=(*row.train_args, "--set", f"train.seed={seed}", "--set", f"data.seed={seed}"))
            for seed in range(1, noisy_seeds) for row in pair
        ]  # fmt: skip
        extra += [fixed.continued(longer + noisy, f"{stem}-{longer + noisy}"), *pair, *seeds]
    # Fallbacks: the guided model for samples with hints, the unguided one (same steps) for the others.
    unguided = continued[0].name
    extra += [fallback_row(f"t6-{MODEL}-fallback", continued[1].name, unguided)]
    if noisy:
        extra += [fallback_row(f"t6-{MODEL}-fallback-noisy", noisy_row.name, unguided)]
    return base + continued + [dataclasses.replace(warm, init=base[0].name), adapter, *extra]


def fallback_row(name: str, guided: str, unguided: str) -> Row:
    """Row ``name``: ``mvg fallback`` of the rows ``guided`` and ``unguided`` (nothing trained; its
    guidance is ``guided``'s)."""
    return Row(name, ("--guidance", "fmvg"), 0, fallback=(guided, unguided))


#: Conditions also tested on the HoloLens test part (real sensor depth, no fine-tuning).
HOLOLENS_CONDITIONS = ("d0", "d0.03")


def _guidance(row: Row) -> str:
    """The hint mode ``row`` is trained with (its ``--guidance`` argument)."""
    return row.train_args[row.train_args.index("--guidance") + 1]


def test_names() -> list[str]:
    return [f"synth-{c}" for c in CONDITIONS] + [f"hololens-{c}" for c in HOLOLENS_CONDITIONS]


def summary(table_rows: list[Row]) -> str:
    """A markdown table of ``err_rel_0.02`` with a column per test condition and a row per model
    (an unguided model's one evaluation stands for every condition); missing results are blank."""
    tests = test_names()
    lines = ["| row | " + " | ".join(tests) + " |", "|---|" + "---|" * len(tests)]
    for row in table_rows:
        cells = []
        for test in tests:
            if _guidance(row) == "none":  # evaluated once, at the default condition
                test = "hololens-d0.03" if test.startswith("hololens") else "synth-d0.03"
            path = RESULTS / f"{row.name}__{test}.json"
            cells.append(f"{json.loads(path.read_text())['err_rel_0.02']:.3f}" if path.is_file() else "")
        if any(cells):
            lines.append(f"| {row.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(*args: int) -> int:
    """Print and publish the table of the rows of ``rows(*args)``."""
    table_rows = rows(*args)
    note = "`err_rel_0.02` by test condition (`synth-*`: synthetic test scenes, `hololens-*`: HoloLens test part):\n\n"
    return publish(
        "Table 6: hint density, noise and outliers at test time (synthetic test scenes)",
        [row.name for row in table_rows], test_names(), note=note + summary(table_rows),
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = experiment_parser(__doc__, 600)
    parser.add_argument("--longer", type=int, default=0, help="also continue every model to this many steps")
    parser.add_argument("--adapter-longer", type=int, default=0,
                        help="also continue the hint-branch row to this many (branch) steps")
    parser.add_argument("--copy-longer", type=int, default=0,
                        help="also continue the guided-regulariser row to this many steps")
    parser.add_argument("--noisy", type=int, default=0,
                        help="also continue the --longer fixed-density model this many steps with noise and outliers")
    parser.add_argument("--noisy-seeds", type=int, default=1, help="seeds of the --noisy row and its restarted control")
    args = parser.parse_args(argv)
    row_args = (args.iters, args.longer, args.adapter_longer, args.copy_longer, args.noisy, args.noisy_seeds)
    configure_logging()
    if args.report_only:
        return report(*row_args)
    for row in rows(*row_args):
        train(row)
        for condition, extra in CONDITIONS.items():
            # The unguided model ignores hints: one evaluation stands for every condition.
            if _guidance(row) == "none" and condition != "d0.03":
                continue
            evaluate(row, synth_test("--guidance", "fmvg", *extra, name=f"synth-{condition}"))
            if condition in HOLOLENS_CONDITIONS:
                evaluate(row, hololens_test("--guidance", "fmvg", *extra, name=f"hololens-{condition}"))
    return report(*row_args)


if __name__ == "__main__":
    sys.exit(main())
