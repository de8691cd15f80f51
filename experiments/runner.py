"""Shared driver of the experiment scripts: resumable training rows and cached evaluations.

Every row is trained with ``mvg train`` into ``$MVG_RUNS/<row>`` (default ``runs/`` in the
repository, git-ignored) and resumed with ``--resume`` when a ``last.pt`` exists, so an interrupted
script continues where it stopped. Each evaluation is one ``mvg eval --json`` call whose result is
kept in ``experiments/results/<row>__<test>.json``; a cached result is reused unless the checkpoint
is newer. The scripts print their tables and write them to sections of docs/RESULTS.md or of its
table pages under docs/results/ (:data:`RESULT_PAGES`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = Path(os.environ.get("MVG_RUNS", REPO / "runs"))
RESULTS = REPO / "experiments" / "results"
SHARED_DATA = Path(os.environ.get("MVG_SHARED_DATA", REPO.parent / "shared" / "data"))
log = logging.getLogger("experiments")


@dataclass(frozen=True)
class Row:
    """One trained model: ``mvg train`` arguments (without --out/--resume/--init)."""

    name: str
    train_args: tuple[str, ...]
    iters: int
    init: str | None = None  # name of the row whose checkpoint initialises this one (fine-tuning)
    threads: int = 1
    extends: str | None = None  # name of a row this one continues exactly (its schedule, longer)
    fallback: tuple[str, str] | None = None  # (guided row, unguided row) combined by `mvg fallback`, not trained

    def continued(self, iters: int, name: str | None = None) -> Row:
        """This row's run continued exactly to ``iters`` steps, as row ``name`` (``<name>-<iters>``)."""
        return replace(self, name=name or f"{self.name}-{iters}", iters=iters, extends=self.name)


@dataclass(frozen=True)
class Test:
    """One evaluation set: ``mvg eval`` arguments (without --ckpt/--json)."""

    name: str
    eval_args: tuple[str, ...]
    overrides: Mapping[str, Sequence[str]] = field(default_factory=dict)  # per-row extra args


def _env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    return env


def _mvg(args: Sequence[str], threads: int) -> None:
    cmd = [sys.executable, "-m", "mvg", *args]
    log.info("$ mvg %s", " ".join(args))
    subprocess.run(cmd, check=True, env=_env(threads), cwd=REPO)


def checkpoint_step(path: Path) -> int:
    import torch

    return int(torch.load(path, map_location="cpu", weights_only=False).get("step", 0))


def train(row: Row) -> Path:
    """Train (or resume) ``row``; return its ``last.pt``."""
    out = RUNS / row.name
    last = out / "last.pt"
    if row.fallback is not None:  # rebuilt whenever a part is newer
        parts = [RUNS / part / "last.pt" for part in row.fallback]
        for part, path in zip(row.fallback, parts):
            if not path.is_file():
                raise FileNotFoundError(f"{path}: train row {part!r} first (row {row.name!r} combines it)")
        if not last.is_file() or any(p.stat().st_mtime > last.stat().st_mtime for p in parts):
            _mvg(["fallback", "--guided", str(parts[0]), "--unguided", str(parts[1]), "--out", str(last)], row.threads)
        return last
    if last.is_file():
        if checkpoint_step(last) >= row.iters:
            return last
        _mvg(["train", "--resume", str(last), "--iters", str(row.iters)], row.threads)
        return last
    if row.extends is not None:  # resume the other row's run bit for bit, into this row's folder
        _mvg(["train", "--resume", str(RUNS / row.extends / "last.pt"), "--out", str(out), "--iters", str(row.iters)], row.threads)
        return last
    args = ["train", *row.train_args, "--iters", str(row.iters), "--out", str(out)]
    if row.init is not None:
        args += ["--init", str(RUNS / row.init / "last.pt")]
    _mvg(args, row.threads)
    return last


def _cached_json(row: Row, result: Path, command: Sequence[str], threads: int) -> dict:
    """``result``'s JSON, written first by ``mvg <command> --ckpt CKPT ... --json result`` unless it is
    newer than ``row``'s checkpoint (``command`` gets ``--ckpt`` and ``--json`` appended)."""
    ckpt = RUNS / row.name / "last.pt"
    if result.is_file() and ckpt.is_file() and result.stat().st_mtime >= ckpt.stat().st_mtime:
        return json.loads(result.read_text())
    if not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt}: train row {row.name!r} first")
    result.parent.mkdir(parents=True, exist_ok=True)
    _mvg([*command, "--ckpt", str(ckpt), "--json", str(result)], threads)
    return json.loads(result.read_text())


def evaluate(row: Row, test: Test, *, threads: int = 2) -> dict:
    """Metrics of ``row``'s checkpoint on ``test`` (cached in experiments/results)."""
    extra = list(test.overrides.get(row.name, ()))
    return _cached_json(row, RESULTS / f"{row.name}__{test.name}.json", ["eval", *test.eval_args, *extra], threads)


def reconstruct(row: Row, scene: Path, *, threads: int = 2) -> dict:
    """``mvg reconstruct --json`` of ``row``'s checkpoint on one scene (hints as trained; cached in
    experiments/results/clouds): depth metrics and the fused cloud's accuracy/completeness."""
    out = RUNS / "recon" / row.name / scene.name
    command = ["reconstruct", "--scene", str(scene), "--out", str(out), "--seed", "0"]
    return _cached_json(row, RESULTS / "clouds" / f"{row.name}__{scene.name}.json", command, threads)


def split_scenes(root: str | Path, split: str) -> list[Path]:
    """The scene folders listed in ``root/<split>.txt``."""
    root = Path(root)
    return [root / line.strip() for line in (root / f"{split}.txt").read_text().splitlines() if line.strip()]


def mean_cloud_metrics(row: Row, scenes: Sequence[Path], keys: Sequence[str] = ("accuracy", "completeness", "fscore")) -> dict:
    """Mean over ``scenes`` of :func:`reconstruct`'s cloud metrics (scene units), with the scene count."""
    clouds = [reconstruct(row, scene)["cloud"] for scene in scenes]
    clouds = [c for c in clouds if c is not None]

    def mean(k: str) -> float:  # an empty cloud has no accuracy (null): left out of that mean only
        values = [c[k] for c in clouds if c[k] is not None]
        return sum(values) / len(values) if values else float("nan")

    return {"scenes": len(clouds), **{k: mean(k) for k in keys}}


def export_weights(row: Row, dest: Path) -> Path:
    """Write ``row``'s model without optimizer state (small enough to commit) to ``dest``."""
    from mvg.checkpoint import load_checkpoint, save_checkpoint
    from mvg.models import model_from_config

    ckpt = load_checkpoint(RUNS / row.name / "last.pt")
    model = model_from_config(ckpt["model"])
    model.load_state_dict(ckpt["state_dict"])
    save_checkpoint(dest, model, step=ckpt["step"], epoch=ckpt.get("epoch", 0), config=ckpt.get("config"))
    return dest


#: The HoloLens walk-through (140 frames, real sensor depth) and its keyframe list (DeepVideoMVS's:
#: a reference and up to 3 sources per line).
HOLOLENS = SHARED_DATA / "dvmvs-hololens"
HOLOLENS_KEYFRAMES = "keyframes/keyframe+hololens-dataset+000+nmeas+3"
#: The sequence split in time, as ``--frames`` selections: the first 60 % of its frames (00003 to
#: 00086) for fine-tuning, the rest (00087 to 00142), the *test part*, for testing. A selection
#: leaves the other frames out as references and as sources, so no test frame is seen in
#: fine-tuning; a part gives the samples and hints of a folder holding only its frames
#: (tests/test_frames.py).
HOLOLENS_PARTS = {"finetune": ":00086", "test": "00087:"}


def hololens(part: str, *, check: bool = True) -> dict[str, str]:
    """The dataset options (``RGBDSequenceDataset`` keywords) of a part of the HoloLens sequence:
    its keyframes and its frames (``check``: the sequence must be there)."""
    if check and not HOLOLENS.is_dir():
        raise FileNotFoundError(f"{HOLOLENS}: the HoloLens sequence is needed (set MVG_SHARED_DATA)")
    return {"keyframes": HOLOLENS_KEYFRAMES, "frames": HOLOLENS_PARTS[part]}


def hololens_args(part: str, *, command: str = "eval", check: bool = True, root: str | None = None) -> tuple[str, ...]:
    """The ``mvg eval`` (or ``mvg train``) data arguments of a part of the HoloLens sequence: the
    sequence (``root``: as written, default its path), its layout (mm depth, camera-to-world
    poses), keyframes and frames."""
    options = hololens(part, check=check)
    keyframes = ("--data-option", f"keyframes={options['keyframes']}")
    if command == "train":
        keyframes = ("--set", f"data.options.keyframes={options['keyframes']}")
    return ("--data", root or str(HOLOLENS), "--layout", "rgbd", "--poses", "world_from_cam", "--depth-scale", "1000",
            "--frames", options["frames"], *keyframes)  # fmt: skip


def shown(path: Path) -> str:
    """``path`` as the docs write it: relative to the repository (``../shared/data/...``)."""
    return os.path.relpath(path, REPO)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def fmt(value: object) -> str:
        return f"{value:.4f}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


#: Sections that live on a page of their own, ``docs/results/<page>`` (title -> page); every other
#: section is one of docs/RESULTS.md, whose top is the summary that links to these pages.
RESULT_PAGES: dict[str, str] = {
    "Table 4 / 5b: unguided vs fmvg, synthetic training, HoloLens test": "table4.md",
    "Table 1: MVSNet ablation of the guidance (synthetic training)": "table1.md",
    "Table 2: guided depth completion vs guided MVS (synthetic training)": "table2.md",
    "Table 3: CAS-MVSNet-fmvg, guided stages and hint downsampling": "table3.md",
    "Table 6: hint density, noise and outliers at test time (synthetic test scenes)": "table6.md",
    "Error against hint density: the fills, the unguided network and the recommended model": "density.md",
    "Upstream weights: PatchmatchNet from DTU, fine-tuned with guidance": "pretrained.md",
    "Every pixel at native size: the in-memory estimator on the HoloLens test keyframes": "density.md",
    "Fused point clouds at native size: every HoloLens test frame": "density.md",
}


def results_page(title: str) -> Path:
    """The markdown file that holds the section ``## title``: its page under docs/results/, or docs/RESULTS.md."""
    page = RESULT_PAGES.get(title)
    return REPO / "docs" / ("RESULTS.md" if page is None else f"results/{page}")


def write_results_section(title: str, body: str) -> None:
    """Replace (or append) the section ``## title`` of its page (:func:`results_page`)."""
    from mvg.fsutil import atomic_write_text

    path = results_page(title)
    if path.is_file():
        text = path.read_text()
    elif title in RESULT_PAGES:
        text = f"# Results: {title.split(':')[0]}\n\nThe full table behind the summary in [../RESULTS.md](../RESULTS.md).\n"
    else:
        text = "# Results\n"
    marker = f"## {title}\n"
    section = f"{marker}\n{body.strip()}\n\n"
    if marker in text:
        head, rest = text.split(marker, 1)
        nxt = rest.find("\n## ")
        text = head + section + (rest[nxt + 1 :] if nxt >= 0 else "")
    else:
        text = text.rstrip() + "\n\n" + section
    atomic_write_text(path, text)


# -- the protocol every table shares ------------------------------------------------------------

#: Metrics printed by the tables (see mvg.evaluate).
METRICS = ("err_rel_0.01", "err_rel_0.02", "err_rel_0.05", "mae", "err_rel_0.02_nonhint", "mae_nonhint")


def synth_scenes(name: str, *, scenes: int, views: int, height: int, width: int, seed: int) -> str:
    """``$MVG_RUNS/data/<name>``: ``mvg synth`` scenes, generated once (kept when its train.txt exists)."""
    root = RUNS / "data" / name
    if not (root / "train.txt").is_file():
        subprocess.run(
            [sys.executable, "-m", "mvg", "synth", "--out", str(root), "--scenes", str(scenes), "--views", str(views),
             "--height", str(height), "--width", str(width), "--seed", str(seed)],
            check=True, cwd=REPO,
        )  # fmt: skip
    return str(root)


def synth_data() -> str:
    """The synthetic training/test scenes (``mvg synth``, 64 scenes of 8 views at 128x160, seed 2026),
    generated once into ``$MVG_RUNS/data/synth128``; 52 train / 6 val / 6 test scenes."""
    return synth_scenes("synth128", scenes=64, views=8, height=128, width=160, seed=2026)


def synth_row(name: str, model: str, guidance: str, iters: int, *extra: str, density: float = 0.03) -> Row:
    """A row trained on the synthetic train split: 5 views, Adam at a constant 1e-3, batch 1."""
    return Row(
        name,
        ("--model", model, "--guidance", guidance, "--data", synth_data(), "--split", "train", "--views", "5",
         "--density", f"{density:g}", "--lr", "1e-3", "--workers", "1", "--checkpoint-every", "100",
         "--log-every", "25", *extra),
        iters,
    )  # fmt: skip


def synth_test(*extra: str, name: str = "synth-test") -> Test:
    """The 48 test images of the synthetic scenes (fixed hints, seed 0; hints as trained unless ``extra``)."""
    return Test(name, ("--data", synth_data(), "--split", "test", "--views", "5", "--seed", "0", *extra))


def hololens_test(*extra: str, name: str = "hololens-test") -> Test:
    """The HoloLens test part (:data:`HOLOLENS_PARTS`) at 128x192, 3 sources, hints sampled from the sensor depth."""
    return Test(
        name,
        (*hololens_args("test"), "--views", "4", "--density", "0.03", "--seed", "0",
         "--data-option", "height=128", "--data-option", "width=192", *extra),
    )  # fmt: skip


def result_rows(names: Sequence[str], tests: Sequence[str], metrics: Sequence[str] = METRICS) -> list[list[object]]:
    """Table rows ``[row, test, images, *metrics]`` of the cached results that exist."""
    table: list[list[object]] = []
    for name in names:
        for test in tests:
            path = RESULTS / f"{name}__{test}.json"
            if path.is_file():
                values = json.loads(path.read_text())
                table.append([name, test, values["images"], *(values[m] for m in metrics)])
    return table


def publish(title: str, names: Sequence[str], tests: Sequence[str], *, note: str = "") -> int:
    """Print the table of the cached results of rows ``names`` on ``tests`` and write it (with
    ``note`` below it) to the docs/RESULTS.md section ``title``; 1 if there is none yet."""
    table = result_rows(names, tests)
    if not table:
        print("no results yet")
        return 1
    body = markdown_table(["row", "test", "images", *METRICS], table) + (f"\n\n{note}" if note else "")
    print(body)
    write_results_section(title, body)
    return 0


def experiment_parser(doc: str | None, iters: int) -> argparse.ArgumentParser:
    """The options every table script has: ``--iters`` and ``--report-only``."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iters", type=int, default=iters, help="training steps of every row")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the table from experiments/results")
    return parser


def configure_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
