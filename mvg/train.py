"""Training: Adam, periodic atomic checkpoints, bit-for-bit resume, CSV log, AMP and DDP.

:func:`train` runs one :class:`mvg.config.ExperimentConfig`. The output folder holds
``config.yaml``, ``last.pt`` (the latest checkpoint, rewritten atomically every
``checkpoint_every`` steps and at the end) and ``metrics.csv`` (one row every ``log_every``
steps, rewritten atomically with each checkpoint so that it always matches ``last.pt``).

**Determinism.** Model initialisation is seeded from ``train.seed``; the data order of epoch ``e``
is a permutation drawn from ``seed + e`` (``torch.utils.data.DistributedSampler``, also with one
process); the dataset's hints come from ``mvg.hints.derive_seed(seed, epoch, index)`` via
``dataset.set_epoch``, so DataLoader workers produce the same hints as the main process. Step
``s`` is batch ``s mod n`` of epoch ``s // n`` (``n`` batches per epoch, incomplete batches
dropped), which is what makes ``resume`` continue exactly where a run stopped: model, optimizer,
AMP scaler and the torch RNG are restored from the checkpoint and the epoch's remaining batches
are replayed in the same order.

**Distributed.** Launched by ``torchrun`` (``WORLD_SIZE`` > 1 in the environment), every process
joins a ``torch.distributed`` process group (``gloo`` on the CPU, ``nccl`` on CUDA), wraps the
network in ``DistributedDataParallel`` and reads its share of each epoch through the
``DistributedSampler``. Rank 0 writes the checkpoints and the log. ``batch_size`` is per process.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import logging
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from mvg.checkpoint import load_checkpoint, restore_model, rng_state, save_checkpoint, set_rng_state
from mvg.config import DataConfig, ExperimentConfig, dump_config, from_dict, to_dict
from mvg.errors import CheckpointError
from mvg.evaluate import DepthMetrics, to_device
from mvg.fsutil import atomic_write_text

if TYPE_CHECKING:
    from mvg.data import MVSDataset, RGBDSequenceDataset
    from mvg.models import MVSModel

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "last.pt"
METRICS_NAME = "metrics.csv"
CONFIG_NAME = "config.yaml"


# ----------------------------------------------------------------------------- data


def build_dataset(data: DataConfig, *, split: str | None = None) -> MVSDataset | RGBDSequenceDataset:
    """The dataset a :class:`DataConfig` describes.

    ``split`` is used when ``data.split`` is None and the root has that list (``train.txt``...):
    training passes ``"train"`` so that a dataset root's val/test scenes stay out of training.

    ``layout="mvsnet"``: :class:`mvg.data.MVSDataset`; ``"rgbd"``: :class:`mvg.data.RGBDSequenceDataset`.
    """
    from mvg.data import MVSDataset, RGBDSequenceDataset
    from mvg.errors import DataError

    root = Path(data.root)
    if not data.root:
        raise ValueError("data.root: expected a scene folder or dataset root, got nothing (use --data DIR)")
    if not root.exists():
        raise DataError(root, "data folder not found")
    common: dict[str, Any] = {
        "guidance": data.guidance,
        "density": data.density,
        "num_views": data.num_views,
        "seed": data.seed,
        **data.options,
    }
    if data.layout == "rgbd":
        if data.poses is None:
            raise ValueError("poses: the rgbd layout needs the pose file's convention (--poses cam_from_world or world_from_cam)")
        if data.hint_source != "gt":
            raise ValueError(f"hint_source: the rgbd layout samples hints from its depth maps, got {data.hint_source!r}")
        return RGBDSequenceDataset(root, poses=data.poses, depth_scale=data.depth_scale, **common)
    if data.split is None and split is not None and not (root / f"{split}.txt").is_file():
        split = None
    return MVSDataset(root, split=data.split or split, hint_source=data.hint_source, **common)


def set_epoch(dataset: Any, epoch: int) -> None:
    """Tell a dataset (or a Subset / ConcatDataset of them) which epoch is drawn."""
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    for inner in getattr(dataset, "datasets", ()):  # ConcatDataset
        set_epoch(inner, epoch)
    if hasattr(dataset, "dataset"):  # Subset
        set_epoch(dataset.dataset, epoch)


@dataclass(frozen=True)
class DistEnv:
    """This process's place in a torchrun launch (world size 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environ(cls) -> DistEnv:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        return cls(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def epoch_batches(dataset: Dataset, *, epoch: int, batch_size: int, seed: int, dist: DistEnv) -> list[list[int]]:
    """This process's batches of ``epoch``: a seeded permutation, split over the ranks.

    Every rank gets the same number of full batches (the tail of the permutation is dropped).
    """
    sampler: DistributedSampler[int] = DistributedSampler(
        dataset, num_replicas=dist.world_size, rank=dist.rank, shuffle=True, seed=seed, drop_last=True
    )
    sampler.set_epoch(epoch)
    indices = list(sampler)
    count = len(indices) // batch_size
    return [indices[i * batch_size : (i + 1) * batch_size] for i in range(count)]


def _loader(dataset: Dataset, batches: Sequence[Sequence[int]], *, workers: int, seed: int, pin: bool) -> DataLoader:
    return DataLoader(
        dataset,
        batch_sampler=[list(batch) for batch in batches],
        num_workers=workers,
        pin_memory=pin,
        # a private generator: creating a loader must not draw from the global torch RNG
        generator=torch.Generator().manual_seed(seed),
        persistent_workers=False,
    )


# ----------------------------------------------------------------------------- devices


def resolve_device(name: str, dist: DistEnv = DistEnv()) -> torch.device:
    """``"auto"`` -> CUDA if available else CPU; under torchrun on CUDA, ``cuda:LOCAL_RANK``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA support" if torch.version.cuda is None else "torch finds no CUDA device"
            raise ValueError(f"device: {name!r} requested but CUDA is not available here ({why}); use 'cpu' or 'auto'")
        if dist.distributed:
            device = torch.device("cuda", dist.local_rank)
        elif device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        torch.cuda.set_device(device)
    return device


# ----------------------------------------------------------------------------- metrics log


class MetricsLog:
    """Rows of training metrics kept in memory and written atomically to ``metrics.csv``.

    With ``tensorboard`` the same scalars go to a TensorBoard event file as they arrive.
    """

    def __init__(self, path: Path, *, tensorboard: bool = False) -> None:
        self.path = path
        self.rows: list[dict[str, float]] = []
        self._writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ValueError(
                    "tensorboard: the 'tensorboard' package is not installed (pip install tensorboard, or drop --tensorboard)"
                ) from None
            self._writer = SummaryWriter(str(path.parent / "tensorboard"))

    def load(self, up_to_step: int) -> None:
        """Read an existing log, keeping the rows of steps ``<= up_to_step`` (for a resume)."""
        if not self.path.is_file():
            return
        with open(self.path, newline="", encoding="utf-8") as handle:
            for row in csv.DictReader(handle):
                parsed = {k: float(v) for k, v in row.items() if v not in ("", None)}
                if parsed.get("step", math.inf) <= up_to_step:
                    self.rows.append(parsed)

    def append(self, row: Mapping[str, float]) -> None:
        self.rows.append(dict(row))
        if self._writer is not None:
            step = int(row["step"])
            for key, value in row.items():
                if key != "step":
                    self._writer.add_scalar(f"train/{key}", value, step)

    def flush(self) -> None:
        fields: list[str] = []
        for row in self.rows:
            fields.extend(k for k in row if k not in fields)
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: (int(v) if k in ("step", "epoch") else repr(float(v))) for k, v in row.items()})
        atomic_write_text(self.path, buffer.getvalue())
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """The rows of a ``metrics.csv`` as floats."""
    out = MetricsLog(Path(path))
    out.load(up_to_step=math.inf)  # type: ignore[arg-type]
    return out.rows


# ----------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` did: final step, checkpoint path, last logged loss."""

    step: int
    checkpoint: Path
    metrics: Path
    loss: float


def build_network(config: ExperimentConfig) -> MVSModel:
    """The network of ``config``, initialised from ``train.seed`` (the global RNG is left as it was)."""
    from mvg.models import build_model

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.train.seed)
        return build_model(
            config.model.name,
            guided=config.data.guided,
            guidance=config.model.guidance_config(),
            **config.model.options,
        )


def with_init_options(config: ExperimentConfig, checkpoint: Mapping[str, Any]) -> ExperimentConfig:
    """``config`` with the network options of an ``--init`` checkpoint that ``config`` leaves unset.

    The fields of the checkpoint network's ``Config`` that differ from their defaults (its
    architecture, or the upstream-exact options of an imported network) become ``model.options``
    unless ``config`` names them, so a run started from the weights builds the network they fit.
    """
    from mvg.models import model_class

    saved = checkpoint["model"].get("config") or {}
    defaults = {
        f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
        for f in dataclasses.fields(model_class(config.model.name).Config)  # type: ignore[attr-defined]
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
    }
    carried = {
        key: list(value) if isinstance(value, tuple) else value
        for key, value in saved.items()
        if key not in config.model.options and (key not in defaults or value != defaults[key])
    }
    if not carried:
        return config
    log.info("model options from the --init checkpoint: %s", ", ".join(f"{k}={v}" for k, v in carried.items()))
    model = dataclasses.replace(config.model, options={**carried, **config.model.options})
    return dataclasses.replace(config, model=model)


def _prefixes(names: Sequence[str]) -> str:
    """``["a.b.w", "a.b.v", "c.w"]`` -> ``"a.b.*, c.*"`` (the modules of parameter names)."""
    return ", ".join(sorted({n.rsplit(".", 1)[0] + ".*" for n in names}))


def freeze_modules(net: torch.nn.Module, names: Sequence[str]) -> list[torch.nn.Module]:
    """Stop training the submodules ``names`` of ``net`` (``requires_grad`` off); return them.

    Raises:
        ValueError: a name is not a submodule of ``net``, or freezing leaves nothing to train.
    """
    modules = dict(net.named_modules())
    frozen = []
    for name in names:
        if name not in modules or not name:
            children = sorted(n for n, _ in net.named_children())
            raise ValueError(f"train.freeze: {name!r} is not a submodule of {type(net).__name__}; expected some of {children}")
        frozen.append(modules[name])
        modules[name].requires_grad_(False)
    if names and not any(p.requires_grad for p in net.parameters()):
        raise ValueError(f"train.freeze: {list(names)} leaves no weights to train")
    return frozen


def _resume_checkpoint(config: ExperimentConfig, resume: str | Path | bool | None) -> tuple[Path | None, dict | None]:
    if not resume:
        return None, None
    path = Path(config.train.out) / CHECKPOINT_NAME if resume is True else Path(resume)
    ckpt = load_checkpoint(path, model_name=config.model.name)
    saved = ckpt.get("config")
    if saved is None:
        raise CheckpointError(f"{path}: holds no training config; use --init to start a new run from its weights")
    if ckpt.get("optimizer") is None:
        raise CheckpointError(
            f"{path}: holds weights only (no optimizer state), so its run cannot be continued; "
            "use --init to start a new run from its weights"
        )
    saved_cfg = from_dict(saved)
    for section in ("model", "data"):
        if getattr(saved_cfg, section) != getattr(config, section):
            ours, theirs = to_dict(config)[section], saved[section]
            diff = sorted(k for k in ours if ours[k] != theirs.get(k))
            raise CheckpointError(
                f"{path}: cannot resume with a different {section} configuration (changed: {', '.join(diff)})"
            )
    for key in ("batch_size", "seed"):
        if getattr(saved_cfg.train, key) != getattr(config.train, key):
            raise CheckpointError(f"{path}: cannot resume with a different train.{key} (the data order would change)")
    return path, ckpt


def _batch_metrics(outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> dict[str, float]:
    acc = DepthMetrics()
    gt = torch.where(batch["mask"].bool(), batch["depth"], torch.zeros_like(batch["depth"]))
    hints = batch["hints"][:, 0] if "hints" in batch else None
    acc.update(outputs["depth"].detach().float().cpu(), gt.cpu(), None if hints is None else hints.cpu())
    return {k: v for k, v in acc.compute().items() if k != "images" and math.isfinite(v)}


@contextlib.contextmanager
def _process_group(dist: DistEnv, device: torch.device) -> Iterator[None]:
    if not dist.distributed:
        yield
        return
    import torch.distributed as tdist

    created = not tdist.is_initialized()
    if created:
        tdist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    try:
        yield
    finally:
        if created:
            tdist.destroy_process_group()


class _Trainer:
    """The state of one training process and the steps of its loop."""

    def __init__(
        self,
        config: ExperimentConfig,
        dist: DistEnv,
        device: torch.device,
        amp: bool,
        init: tuple[Path, Mapping[str, Any]] | None = None,
    ) -> None:
        tc = config.train
        self.config, self.dist, self.device, self.amp = config, dist, device, amp
        self.out = Path(tc.out)
        self.net = build_network(config)
        if init is not None:  # before the data: a checkpoint that does not fit fails at once
            # Weights the checkpoint lacks (a new hint branch) keep their fresh initialisation.
            new = restore_model(self.net, init[1], path=init[0], allow_missing=True)
            log.info("initialised %s from %s", config.model.name, init[0])
            if new:
                log.warning("%d tensors not in %s start fresh: %s", len(new), init[0], _prefixes(new))
        self.frozen = freeze_modules(self.net, tc.freeze)
        self.dataset = build_dataset(config.data, split="train")
        if len(self.dataset) < tc.batch_size * dist.world_size:
            raise ValueError(
                f"batch_size: {len(self.dataset)} training samples cannot fill one batch of {tc.batch_size} "
                f"on each of {dist.world_size} processes"
            )
        self.net.to(device)
        trainable = [p for p in self.net.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(trainable, lr=tc.lr, betas=(0.9, 0.999), weight_decay=tc.weight_decay)
        self.scaler = torch.amp.GradScaler("cuda", enabled=amp)
        self.metrics_log = MetricsLog(self.out / METRICS_NAME, tensorboard=tc.tensorboard and dist.is_main)
        self.num_batches = len(self._batches(0))
        self.step = 0
        self.last_loss = math.nan

    def _batches(self, epoch: int) -> list[list[int]]:
        tc = self.config.train
        return epoch_batches(self.dataset, epoch=epoch, batch_size=tc.batch_size, seed=tc.seed, dist=self.dist)

    def restore(self, ckpt: Mapping[str, Any], path: Path) -> None:
        """Continue from a checkpoint of this run (weights, optimizer, scaler, step, RNG, log)."""
        saved_batches = (ckpt.get("extra") or {}).get("batches_per_epoch")
        if saved_batches not in (None, self.num_batches):
            raise CheckpointError(
                f"{path}: the run had {saved_batches} batches per epoch, now {self.num_batches} "
                "(dataset or number of processes changed)"
            )
        restore_model(self.net, ckpt, path=path)
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if self.amp and ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step = int(ckpt["step"])
        set_rng_state(ckpt.get("rng"))
        self.metrics_log.load(up_to_step=self.step)
        log.info("resumed from %s at step %d", path, self.step)

    def save(self) -> None:
        """Rank 0 writes ``last.pt`` and ``metrics.csv``; every rank waits for it."""
        if self.dist.is_main:
            save_checkpoint(
                self.out / CHECKPOINT_NAME,
                self.net,
                optimizer=self.optimizer,
                scaler=self.scaler if self.amp else None,
                step=self.step,
                epoch=self.step // self.num_batches,
                config=to_dict(self.config),
                rng=rng_state(),
                extra={"batches_per_epoch": self.num_batches, "world_size": self.dist.world_size},
            )
            self.metrics_log.flush()
        if self.dist.distributed:
            import torch.distributed as tdist

            tdist.barrier()

    def train_step(self, model: torch.nn.Module, batch: Mapping[str, Any], epoch: int) -> None:
        """One optimisation step on ``batch``; log and checkpoint when due."""
        tc = self.config.train
        started = time.perf_counter()
        batch = to_device(batch, self.device)
        model.train()
        for module in self.frozen:  # fixed running statistics (and no dropout) where frozen
            module.eval()
        with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.amp):
            outputs = model(batch)
        loss, logs = self.net.loss(outputs, batch)
        if not self.amp and not torch.isfinite(loss):
            raise FloatingPointError(f"step {self.step + 1}: the loss is {float(loss)} (try a lower --lr)")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step += 1
        if self.step % tc.log_every == 0 or self.step == tc.iters:
            row = {"step": self.step, "epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"], **logs}
            row.update(_batch_metrics(outputs, batch))
            row["seconds"] = time.perf_counter() - started
            if self.dist.distributed:
                row["loss"] = _mean_over_ranks(float(loss.detach()), self.device)
            self.last_loss = row["loss"]
            if self.dist.is_main:
                self.metrics_log.append(row)
        if self.step % tc.checkpoint_every == 0 or self.step == tc.iters:
            self.save()

    def run(self, progress: bool) -> None:
        """Epochs of the remaining steps, each from where the step count says it is."""
        from tqdm import tqdm

        tc = self.config.train
        model: torch.nn.Module = self.net
        if self.dist.distributed:
            from torch.nn.parallel import DistributedDataParallel

            model = DistributedDataParallel(self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        if self.dist.is_main:
            atomic_write_text(self.out / CONFIG_NAME, dump_config(self.config))
        if self.step >= tc.iters:
            log.warning("the run is already at step %d of %d: nothing to do (raise --iters to continue)", self.step, tc.iters)
        show = progress and self.dist.is_main
        with tqdm(total=tc.iters, initial=self.step, desc="train", disable=None if show else True) as bar:
            while self.step < tc.iters:
                epoch, position = divmod(self.step, self.num_batches)
                set_epoch(self.dataset, epoch)
                remaining = self._batches(epoch)[position : position + (tc.iters - self.step)]
                loader = _loader(
                    self.dataset, remaining, workers=tc.workers, seed=tc.seed + epoch, pin=self.device.type == "cuda"
                )
                for batch in loader:
                    self.train_step(model, batch, epoch)
                    bar.update(1)
                    bar.set_postfix(loss=f"{self.last_loss:.4g}")


def train(
    config: ExperimentConfig,
    *,
    resume: str | Path | bool | None = None,
    init: str | Path | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train ``config``.

    Args:
        config: the run.
        resume: True (``out/last.pt``) or a checkpoint path: continue that run exactly; the
            model and data sections, batch size and seed must be unchanged (``iters`` may grow).
        init: a checkpoint whose weights initialise the network (fine-tuning, e.g.
            BlendedMVG -> DTU); optimizer and step start afresh. Not combined with ``resume``.
            The network options it was built with carry over unless ``config`` sets them
            (:func:`with_init_options`).
        progress: show a progress bar (rank 0, on a terminal).

    Returns:
        :class:`TrainResult`.
    """
    if resume and init:
        raise ValueError("resume/init: give one of them (resume continues a run, init starts one from weights)")
    dist = DistEnv.from_environ()
    tc = config.train
    device = resolve_device(tc.device, dist)
    amp = device.type == "cuda" if tc.amp is None else tc.amp
    if amp and device.type != "cuda":
        raise ValueError("amp: mixed precision needs a CUDA device (use --device cuda or drop --amp)")
    resume_path, ckpt = _resume_checkpoint(config, resume)
    init_from = None if init is None else (Path(init), load_checkpoint(init, model_name=config.model.name))
    if init_from is not None:
        config = with_init_options(config, init_from[1])
    with _process_group(dist, device), torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(tc.seed)
        trainer = _Trainer(config, dist, device, amp, init=init_from)
        if ckpt is not None and resume_path is not None:
            trainer.restore(ckpt, resume_path)
        try:
            trainer.run(progress)
        finally:
            trainer.metrics_log.close()
    out = Path(tc.out)
    return TrainResult(step=trainer.step, checkpoint=out / CHECKPOINT_NAME, metrics=out / METRICS_NAME, loss=trainer.last_loss)


def _mean_over_ranks(value: float, device: torch.device) -> float:
    import torch.distributed as tdist

    tensor = torch.tensor([value], dtype=torch.float64, device=device)
    tdist.all_reduce(tensor)
    return float(tensor.item()) / tdist.get_world_size()


__all__ = [
    "CHECKPOINT_NAME",
    "CONFIG_NAME",
    "METRICS_NAME",
    "DistEnv",
    "MetricsLog",
    "TrainResult",
    "build_dataset",
    "build_network",
    "epoch_batches",
    "read_metrics",
    "resolve_device",
    "set_epoch",
    "train",
]
