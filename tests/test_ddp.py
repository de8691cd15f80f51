"""Distributed data-parallel training: torchrun, 2 CPU processes, gloo.

The reference is computed here without torch.distributed: one Adam step on the mean of the two
ranks' gradients, each rank's sample taken from the DistributedSampler split of epoch 0.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import torch

from test_train import TINY_OPTIONS, VIEWS, make_tiny_scene, tiny_config

REPO_ROOT = Path(__file__).resolve().parents[1]


def _reference_step(config) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], list[dict[str, torch.Tensor]]]:
    """``(parameters after the step, mean gradient, per-rank gradients)``, by parameter name."""
    from torch.utils.data import default_collate

    from mvg.data.datasets import build_dataset, set_epoch
    from mvg.device import DistEnv
    from mvg.train import build_network, epoch_batches

    net = build_network(config)
    dataset = build_dataset(config.data, split="train")
    set_epoch(dataset, 0)
    grads = []
    for rank in range(2):
        (batch_indices, *_) = epoch_batches(dataset, epoch=0, batch_size=1, seed=config.train.seed, dist=DistEnv(rank, 2, rank))
        replica = copy.deepcopy(net).train()
        batch = default_collate([dataset[i] for i in batch_indices])
        loss, _ = replica.loss(replica(batch), batch)
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in replica.named_parameters()})
    optimizer = torch.optim.Adam(net.parameters(), lr=config.train.lr, betas=(0.9, 0.999))
    mean = {name: (grads[0][name] + grads[1][name]) / 2 for name in grads[0]}
    for name, param in net.named_parameters():
        param.grad = mean[name]
    optimizer.step()
    return {n: p.detach().clone() for n, p in net.named_parameters()}, mean, grads


def test_torchrun_two_cpu_processes_match_the_averaged_gradient_step(tmp_path):
    from mvg.checkpoint import load_checkpoint

    scene = make_tiny_scene(tmp_path / "scene")
    out = tmp_path / "run"
    config = tiny_config(scene, out, guidance="fmvg", iters=1, checkpoint_every=1)
    argv = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "mvg", "train", "--model", "mvsnet", "--guidance", "fmvg", "--data", str(scene),
        "--density", str(config.data.density), "--views", str(VIEWS), "--data-seed", str(config.data.seed),
        "--iters", "1", "--lr", str(config.train.lr), "--device", "cpu", "--out", str(out),
        *[f"--set=model.options.{k}={v}" for k, v in TINY_OPTIONS.items()],
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 1 and ckpt["extra"]["world_size"] == 2
    assert ckpt["extra"]["batches_per_epoch"] == VIEWS // 2  # 3 samples over 2 ranks: 1 full batch each
    expected, mean_grad, rank_grads = _reference_step(config)
    for name, value in expected.items():
        torch.testing.assert_close(ckpt["state_dict"][name], value, rtol=1e-5, atol=1e-6, msg=name)
    # Adam's first moment after one step is (1 - beta1) * gradient: the all-reduced mean
    names = list(expected)  # optimizer state is indexed in parameters() order
    state = ckpt["optimizer"]["state"]
    assert len(state) == len(names)
    for index, name in enumerate(names):
        torch.testing.assert_close(state[index]["exp_avg"], 0.1 * mean_grad[name], rtol=1e-4, atol=1e-6, msg=name)
    differs = [not torch.allclose(mean_grad[n], rank_grads[0][n], rtol=1e-3) for n in names]
    assert sum(differs) > len(names) // 2  # the two ranks saw different samples


def test_dist_env_from_torchrun_variables(monkeypatch):
    from mvg.device import DistEnv

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert DistEnv.from_environ() == DistEnv(0, 1, 0)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    env = DistEnv.from_environ()
    assert env == DistEnv(3, 4, 1) and env.distributed and not env.is_main
