"""Multi-process training (torchrl_skills.utils.distributed): per-rank shards, one DDP step equal to one step of one
process on the global batch, and a killed 2-process run that resumes to the uninterrupted weights.

The 2-process tests run ``tests/utils/ddp_worker.py`` under torchrun (CPU, gloo, ``--standalone`` picks a free port).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.testing import make_dataset, write_multitask_demos
from torchrl_skills.utils import distributed
from torchrl_skills.utils.distributed import shard_batches
from torchrl_skills.utils.training import checkpoint_path

WORKER = Path(__file__).with_name("ddp_worker.py")
ROOT = Path(__file__).resolve().parents[2]


def _launch(args, nproc: int = 2, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable] + (["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
                              if nproc > 1 else []) + [str(WORKER), *map(str, args)]
    base = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR",
                                                             "MASTER_PORT")}
    base.update(OMP_NUM_THREADS="1", TORCHRL_SKILLS_NO_PROGRESS="1", **(env or {}))
    return subprocess.run(cmd, env=base, capture_output=True, text=True, timeout=240, cwd=ROOT)


def _ok(proc):
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a)


def test_one_process_helpers_are_no_ops():
    assert (distributed.world_size(), distributed.rank(), distributed.is_main()) == (1, 0, True)
    net = torch.nn.Linear(2, 2)
    assert distributed.wrap_ddp(net) is net
    assert distributed.all_reduce_mean({"loss": 2.0}) == {"loss": 2.0} and distributed.broadcast_object(3) == 3
    assert distributed.gather_rng_states() is None


@pytest.mark.parametrize("world", [2, 3])
def test_shards_are_disjoint_and_make_up_each_global_batch(world):
    for n in range(0, 14):
        for batch_size in range(world, 6):
            order = list(torch.randperm(n, generator=torch.Generator().manual_seed(n)).tolist())
            parts = [shard_batches(order, batch_size, r, world) for r in range(world)]
            assert len({len(p) for p in parts}) == 1  # every rank takes the same number of steps
            for b, glob in enumerate(g for g in (order[i:i + batch_size] for i in range(0, n, batch_size))
                                     if len(g) >= world):
                local = [p[b] for p in parts]
                assert sum(local, []) == glob  # disjoint, and together the global batch, in order
                assert max(map(len, local)) - min(map(len, local)) <= 1 and min(map(len, local)) >= 1


def test_episode_loader_shards_each_global_batch(tmp_path):
    ds = make_dataset(tmp_path / "d", 7, image_keys=())
    ids = lambda loader: [b[keys.EPISODE][:, 0].tolist() for b in loader]  # noqa: E731
    whole = ids(ds.episode_loader(4, seed=3))
    ranks = [ds.episode_loader(4, seed=3, rank=r, world_size=2) for r in (0, 1)]
    assert [len(r) for r in ranks] == [2, 2]
    assert [a + b for a, b in zip(*map(ids, ranks))] == whole
    for r in ranks:
        r.set_epoch(5)
    later = [sum(ids(r), []) for r in ranks]  # another epoch, another permutation: still disjoint and complete
    assert set(later[0]).isdisjoint(later[1]) and sorted(later[0] + later[1]) == list(range(7))
    assert later[0] != sum(ids(ds.episode_loader(4, seed=3, rank=0, world_size=2)), [])
    with pytest.raises(ValueError, match="global batch"):
        ds.episode_loader(1, rank=0, world_size=2)


def test_one_ddp_step_equals_one_process_step_on_the_global_batch(tmp_path):
    """Exact when the loss is a mean with equal per-rank denominators: 4 episodes of 8 steps, 2 per rank, no padding.
    The same launch also trains without DDP (each rank on its own gradient): that broken version must differ."""
    make_dataset(tmp_path / "demos", 4, lengths=[8] * 4, image_keys=(), object_dim=4)
    _ok(_launch(["step", tmp_path], nproc=1))
    _ok(_launch(["step", tmp_path], nproc=2))
    single = torch.load(tmp_path / "single" / "weights_rank0.pt")
    for r in (0, 1):
        ddp = torch.load(tmp_path / "ddp" / f"weights_rank{r}.pt")
        assert _max_diff(ddp, single) < 1e-6
        broken = torch.load(tmp_path / "no_ddp" / f"weights_rank{r}.pt")
        assert _max_diff(broken, single) > 1e-3  # without gradient averaging a rank steps on half the batch
    seen = [json.loads((tmp_path / "ddp" / f"episodes_rank{r}.json").read_text()) for r in (0, 1)]
    assert set(seen[0]).isdisjoint(seen[1]) and sorted(seen[0] + seen[1]) == [0, 1, 2, 3] and len(seen[0]) == 2
    # rank 0 wrote the one checkpoint; its metrics read as the one-process run's
    ckpt = torch.load(checkpoint_path(tmp_path / "ddp" / "checkpoints", 1), weights_only=False)
    ref = torch.load(checkpoint_path(tmp_path / "single" / "checkpoints", 1), weights_only=False)
    assert _max_diff(ckpt["modules"]["model"], ref["modules"]["model"]) < 1e-6 and len(ckpt["rng_ranks"]) == 2
    assert ckpt["history"][0]["num_steps"] == ref["history"][0]["num_steps"] == 32
    assert ckpt["history"][0]["loss"] == pytest.approx(ref["history"][0]["loss"], rel=1e-5)


def test_killed_two_process_run_resumes_to_the_uninterrupted_weights(tmp_path):
    """A stochastic loss (z is sampled): the resumed ranks must continue their own RNG streams, not only the weights."""
    write_multitask_demos(tmp_path / "demos")  # 8 episodes of 7-13 steps: 2 global batches of 4 per epoch
    killed = _launch(["skills", tmp_path, "run", 3, 2])
    assert killed.returncode != 0 and "SIGKILL" in killed.stderr
    ckpts = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in ckpts.glob("ckpt_*.pt")) == ["ckpt_0001.pt", "ckpt_0002.pt"]
    _ok(_launch(["skills", tmp_path, "run,full", 3]))  # resume the killed run, then an uninterrupted one
    assert json.loads((tmp_path / "run" / "result.json").read_text())["resumed_from"] == 2
    assert json.loads((tmp_path / "full" / "result.json").read_text())["resumed_from"] == 0
    load = lambda run, e: torch.load(checkpoint_path(tmp_path / run / "checkpoints", e),  # noqa: E731
                                     weights_only=False)["modules"]["model"]
    assert _max_diff(load("run", 3), load("full", 3)) < 1e-6
    assert _max_diff(load("full", 3), load("full", 2)) > 1e-3  # epoch 3 did train


def test_cli_nproc_runs_a_job_in_two_processes_with_rank_0_writing(tmp_path):
    write_multitask_demos(tmp_path / "demos")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torchrl_skills.recipes.cli", "pretrain-skills", "--preset", "smoke", "--nproc", "2",
           f"data.root={tmp_path / 'demos'}", "data.tasks=[Stack,PickPlaceCan,PickPlaceMilk]", f"log.run_dir={run}",
           "data.batch_size=4"]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    proc = subprocess.run(cmd, env=env | {"OMP_NUM_THREADS": "1", "TORCHRL_SKILLS_NO_PROGRESS": "1"},
                          capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.count('"wall_time_s"') == 1 and '"resumed_from": 0' in proc.stdout  # rank 0's summary only
    assert "rank 0 of 2 (gloo)" in proc.stderr and "rank 1 of 2" not in proc.stderr
    log = (run / "torchrl-skills.log").read_text()
    assert "rank 0 of 2" in log and "rank 1" not in log
    assert (run / "segmentation.png").is_file() and checkpoint_path(run / "checkpoints", 2).is_file()
    payload = torch.load(checkpoint_path(run / "checkpoints", 2), weights_only=False)
    assert len(payload["rng_ranks"]) == 2 and payload["history"][0]["num_batches"] == 2  # 8 episodes, global batch 4


def test_cli_refuses_nproc_for_a_job_that_does_not_train(capsys):
    from torchrl_skills.recipes import cli

    with pytest.raises(SystemExit):
        cli.main(["collect-demos", "--preset", "smoke", "--nproc", "2"])
    assert "multi-process training is for the jobs" in capsys.readouterr().err


def test_study_encoder_pretraining_on_two_processes_shards_syncs_and_resumes(tmp_path):
    """The study's own loop (pretrain_encoder): disjoint per-rank videos, the same weights on both ranks (they differ
    without DDP: checked by hand with DDP_WORKER_BREAK=ddp), and a run SIGKILLed at step 4 that resumes to step 6."""
    make_dataset(tmp_path / "videos", 8, lengths=[12] * 8, image_size=16, state_dim=4, object_dim=6, action_dim=4)
    killed = _launch(["encoder", tmp_path, "run", 6, 4])
    assert killed.returncode != 0 and torch.load(tmp_path / "run" / "enc.pt", weights_only=False)["step"] == 4
    _ok(_launch(["encoder", tmp_path, "run", 6]))
    ckpt = torch.load(tmp_path / "run" / "enc.pt", weights_only=False)
    assert ckpt["step"] == 6 and ckpt["done"] and len(ckpt["rng_ranks"]) == 2
    info = [json.loads((tmp_path / "run" / f"episodes_rank{r}.json").read_text()) for r in (0, 1)]
    assert set(info[0]["train"]).isdisjoint(info[1]["train"]) and len(info[0]["train"]) == len(info[1]["train"]) == 3
    assert info[0]["steps"] == info[1]["steps"] == 6 and info[0]["curve"] == info[1]["curve"]
    w = [torch.load(tmp_path / "run" / f"weights_rank{r}.pt") for r in (0, 1)]
    assert _max_diff(*w) == 0.0
    assert [c[0] for c in ckpt["curve"]] == [2, 4, 6]


def test_bf16_autocast_option_and_missing_cuda_is_named(tmp_path):
    from tensordict import TensorDict

    from torchrl_skills.studies.pretraining import pretrain_encoder
    from torchrl_skills.utils.training import fit

    class Probe(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 1)
            self.dtypes = []

        def forward(self, td):
            y = self.lin(td["x"])
            self.dtypes.append(y.dtype)
            return TensorDict({"loss_sq": y.float().pow(2).mean()}, [])

    data = [TensorDict({"x": torch.ones(4, 3)}, [4])]
    for bf16, want in ((False, torch.float32), (True, torch.bfloat16)):
        net = Probe()
        fit(net, torch.optim.SGD(net.parameters(), lr=0.1), lambda e: data, epochs=1, ckpt_dir=tmp_path / str(bf16),
            modules={"net": net}, bf16=bf16)
        assert net.dtypes == [want] and net.lin.weight.dtype == torch.float32
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device='cuda' but this machine has no usable CUDA"):
            fit(net, torch.optim.SGD(net.parameters(), lr=0.1), lambda e: data, epochs=1, ckpt_dir=tmp_path / "c",
                modules={"net": net}, device="cuda")
        with pytest.raises(ValueError, match="no usable CUDA"):
            pretrain_encoder("vae", None, tmp_path / "e.pt", image_size=16, widths=(8,), blocks_per_stage=1,
                             latent_dim=4, steps=1, batch_frames=2, device="cuda")
