"""Training: configs, data order, bit-for-bit resume, workers, fine-tuning, the metrics log."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from mvg.config import (
    DataConfig,
    ExperimentConfig,
    ModelConfig,
    TrainConfig,
    apply_overrides,
    dump_config,
    from_dict,
    load_config,
    parse_assignment,
    to_dict,
)
from mvg.errors import CheckpointError, DataError

#: A cheap network: 8 hypotheses, 4 feature / regulariser channels.
TINY_OPTIONS = {"num_depths": 8, "feature_base_channels": 4, "reg_base_channels": 4}
HEIGHT, WIDTH, VIEWS = 64, 96, 3


def make_tiny_scene(root: Path, *, seed: int = 0, num_views: int = VIEWS) -> Path:
    """A procedural scene (64x96, 3 views) in the MVSNet layout."""
    from mvg.data.synth import generate_scene, write_scene

    return write_scene(generate_scene(seed, num_views=num_views, height=HEIGHT, width=WIDTH), root)


def tiny_config(scene: Path, out: Path, *, guidance: str = "fmvg", **train) -> ExperimentConfig:
    return ExperimentConfig(
        model=ModelConfig(name="mvsnet", options=TINY_OPTIONS),
        data=DataConfig(root=str(scene), guidance=guidance, density=0.05, num_views=VIEWS, seed=3),
        train=TrainConfig(**{"iters": 4, "lr": 1e-3, "checkpoint_every": 2, "log_every": 1, "device": "cpu", "out": str(out), **train}),
    )


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_tiny_scene(tmp_path_factory.mktemp("data") / "scene")


# --- configuration ----------------------------------------------------------------------------


def test_yaml_round_trip_and_overrides(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(
        "model:\n  name: cas_mvsnet\n  stages: '1,3'\n  options: {num_depths: [16, 8, 4]}\n"
        "data:\n  root: somewhere\n  guidance: fmvg\n  density: 0.05\n"
        "train:\n  lr: 1.0e-4\n  iters: 10\n"
    )
    cfg = load_config(path)
    assert cfg.model.stages == (1, 3) and cfg.model.options == {"num_depths": [16, 8, 4]}
    assert cfg.data.guidance == "fmvg" and cfg.data.guided and cfg.train.lr == 1e-4 and cfg.train.iters == 10
    assert cfg.train.batch_size == TrainConfig().batch_size  # unset fields keep their defaults
    again = tmp_path / "again.yaml"
    again.write_text(dump_config(cfg))
    assert load_config(again) == cfg
    cfg2 = apply_overrides(cfg, {"train.lr": 3, "model.options.num_depths": [8, 4, 2], "model.stages": "all"})
    assert cfg2.train.lr == 3.0 and isinstance(cfg2.train.lr, float)
    assert cfg2.model.options == {"num_depths": [8, 4, 2]} and cfg2.model.stages is None
    assert from_dict(to_dict(cfg2)) == cfg2
    assert parse_assignment("train.lr=1e-4") == ("train.lr", 1e-4)
    assert parse_assignment("data.guidance=none") == ("data.guidance", "none")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("train: {lr: fast}", "train.lr: expected a number"),
        ("train: {iters: 0}", "iters: expected >= 1"),
        ("data: {density: 1.5}", r"density: expected a fraction in \[0, 1\]"),
        ("data: {guidance: lots}", "guidance: expected one of"),
        ("model: {stages: 'x'}", "stages"),
        ("train: {speed: 3}", r"unknown settings \['speed'\]"),
        ("optimizer: {}", "unknown sections"),
        ("[1, 2", "not valid YAML"),
    ],
)
def test_bad_config_files_name_the_file_and_setting(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=message) as info:
        load_config(path)
    assert "bad.yaml" in str(info.value)


def test_bad_overrides():
    with pytest.raises(ValueError, match="unknown setting 'nope'"):
        apply_overrides(ExperimentConfig(), {"train.nope": 1})
    with pytest.raises(ValueError, match="expected an integer"):
        apply_overrides(ExperimentConfig(), {"train.iters": 2.5})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_assignment("train.lr")


# --- data order -------------------------------------------------------------------------------


def test_epoch_batches_partition_a_seeded_permutation():
    from mvg.device import DistEnv
    from mvg.train import epoch_batches

    data = list(range(11))
    one = epoch_batches(data, epoch=0, batch_size=2, seed=5, dist=DistEnv())
    assert len(one) == 5 and all(len(b) == 2 for b in one)
    assert one == epoch_batches(data, epoch=0, batch_size=2, seed=5, dist=DistEnv())
    assert one != epoch_batches(data, epoch=1, batch_size=2, seed=5, dist=DistEnv())
    ranks = [epoch_batches(data, epoch=3, batch_size=2, seed=5, dist=DistEnv(r, 2, r)) for r in range(2)]
    assert len(ranks[0]) == len(ranks[1]) == 2  # 11 -> 10 samples, 5 per rank, 2 full batches each
    flat = [i for r in ranks for b in r for i in b]
    assert len(set(flat)) == len(flat)  # disjoint
    expected = torch.randperm(11, generator=torch.Generator().manual_seed(5 + 3)).tolist()[:10]
    assert [b for r in ranks for batch in r for b in batch] == expected[0:10:2][:4] + expected[1:10:2][:4]


# --- training ---------------------------------------------------------------------------------


def _weights(path: Path) -> dict[str, torch.Tensor]:
    from mvg.checkpoint import load_checkpoint

    return load_checkpoint(path)["state_dict"]


def _assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_resume_continues_bit_for_bit(scene, tmp_path):
    from mvg.checkpoint import load_checkpoint
    from mvg.train import read_metrics, train

    # 3 samples per epoch: 5 steps cross an epoch boundary; the interrupted run stops at step 2
    full = train(tiny_config(scene, tmp_path / "full", iters=5), progress=False)
    assert full.step == 5
    part = train(tiny_config(scene, tmp_path / "part", iters=2), progress=False)
    assert load_checkpoint(part.checkpoint)["step"] == 2
    resumed = train(tiny_config(scene, tmp_path / "part", iters=5), resume=True, progress=False)
    assert resumed.step == 5
    _assert_same_weights(_weights(full.checkpoint), _weights(resumed.checkpoint))
    a, b = load_checkpoint(full.checkpoint), load_checkpoint(resumed.checkpoint)
    assert a["epoch"] == b["epoch"] == 1
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(sa["exp_avg"], sb["exp_avg"]) and torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
    rows_full, rows_resumed = read_metrics(full.metrics), read_metrics(resumed.metrics)
    assert [r["step"] for r in rows_full] == [1, 2, 3, 4, 5]
    assert rows_full == [{**r, "seconds": rf["seconds"]} for r, rf in zip(rows_resumed, rows_full)]
    assert {"loss", "mae", "err_abs_1", "err_rel_0.01", "mae_nonhint", "lr", "epoch"} <= set(rows_full[0])
    assert rows_full[-1]["loss"] != rows_full[0]["loss"]  # the weights did change


def test_workers_produce_the_same_batches(scene, tmp_path):
    from mvg.train import train

    main = train(tiny_config(scene, tmp_path / "w0", iters=2, workers=0), progress=False)
    workers = train(tiny_config(scene, tmp_path / "w2", iters=2, workers=2), progress=False)
    _assert_same_weights(_weights(main.checkpoint), _weights(workers.checkpoint))


def test_init_fine_tunes_from_weights(scene, tmp_path):
    from mvg.checkpoint import load_checkpoint
    from mvg.train import train

    base = train(tiny_config(scene, tmp_path / "base", iters=1), progress=False)
    other_seed = tiny_config(scene, tmp_path / "ft", iters=1, lr=1e-30, seed=99)  # a different init
    tuned = train(other_seed, init=base.checkpoint, progress=False)
    from mvg.train import build_network

    ckpt = load_checkpoint(tuned.checkpoint)
    assert ckpt["step"] == 1  # a new run, counted from 0
    assert len(ckpt["optimizer"]["state"]) > 0 and all(s["step"] == 1 for s in ckpt["optimizer"]["state"].values())
    base_weights = _weights(base.checkpoint)
    fresh = build_network(other_seed).state_dict()
    params = [name for name, _ in build_network(other_seed).named_parameters()]
    # with lr 1e-30 the one step changes nothing: the weights are the base run's, not seed 99's
    for name in params:
        assert torch.allclose(ckpt["state_dict"][name], base_weights[name], rtol=0, atol=1e-20), name
    assert any(not torch.equal(fresh[name], base_weights[name]) for name in params)


def test_resume_and_init_refuse_mismatches(scene, tmp_path):
    from mvg.train import train

    cfg = tiny_config(scene, tmp_path / "run", iters=1)
    train(cfg, progress=False)
    changed = dataclasses.replace(cfg, model=ModelConfig(name="mvsnet", options={**TINY_OPTIONS, "num_depths": 4}))
    with pytest.raises(CheckpointError, match="different model configuration"):
        train(dataclasses.replace(changed, train=dataclasses.replace(cfg.train, iters=2)), resume=True, progress=False)
    other = dataclasses.replace(cfg, model=ModelConfig(name="cas_mvsnet"))
    with pytest.raises(CheckpointError, match="'mvsnet', expected 'cas_mvsnet'"):
        train(other, init=Path(cfg.train.out) / "last.pt", progress=False)
    with pytest.raises(CheckpointError, match="not found"):
        train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, out=str(tmp_path / "none"))), resume=True)


def test_bad_training_input(scene, tmp_path):
    from mvg.train import train

    with pytest.raises(DataError, match="not found"):
        train(tiny_config(tmp_path / "missing", tmp_path / "x"), progress=False)
    with pytest.raises(ValueError, match="amp: mixed precision needs a CUDA device"):
        train(tiny_config(scene, tmp_path / "x", amp=True), progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        train(tiny_config(scene, tmp_path / "x", batch_size=4), progress=False)
    if not _has_tensorboard():
        with pytest.raises(ValueError, match="tensorboard"):
            train(tiny_config(scene, tmp_path / "x", tensorboard=True), progress=False)


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def test_training_fits_one_scene(scene, tmp_path):
    """40 steps on one scene cut the loss and the depth error clearly (the network learns)."""
    from mvg.train import read_metrics, train

    result = train(tiny_config(scene, tmp_path / "fit", iters=40, checkpoint_every=40, lr=3e-3), progress=False)
    rows = read_metrics(result.metrics)
    assert len(rows) == 40

    def mean(key, part):
        return sum(r[key] for r in part) / len(part)

    assert mean("loss", rows[-5:]) < 0.3 * mean("loss", rows[:5])
    assert mean("err_rel_0.05", rows[-5:]) < 0.75 * mean("err_rel_0.05", rows[:5])
