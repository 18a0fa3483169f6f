"""One rank of the 2-process tests of tests/utils/test_distributed.py (run by torchrun, or by plain python as 1 process).

``python ddp_worker.py step OUT``: one BC step on a global batch of 4 fixed-length episodes, trained twice: with
DDP (``OUT/ddp``) and with the gradient averaging removed (``OUT/no_ddp``, the broken version); each rank writes
the episode ids it trained on to ``OUT/<run>/episodes_rank<r>.json``.

``python ddp_worker.py skills OUT RUN[,RUN2...] EPOCHS [KILL_AT]``: skill pretraining (a stochastic loss: it samples
z) for EPOCHS epochs into ``OUT/RUN`` (then ``OUT/RUN2``, ...), resuming what is there; with KILL_AT, rank 0 SIGKILLs itself right after the
checkpoint of epoch KILL_AT is written. ``DDP_WORKER_BREAK=rng`` is the broken version of resume: the ranks do
not restore their own RNG streams from the checkpoint (each takes rank 0's, as a one-process checkpoint has).

``python ddp_worker.py encoder OUT RUN STEPS [KILL_AT]``: the study's encoder pretraining (β-VAE, tiny FitVid) on the
videos of ``OUT/videos`` for STEPS steps into ``OUT/RUN/enc.pt``; with KILL_AT, rank 0 SIGKILLs itself right after
the checkpoint of step KILL_AT. Each rank writes the videos it trained on and its final weights.
``DDP_WORKER_BREAK=ddp`` removes the gradient averaging.
"""
from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import torch

torch.set_num_threads(1)

from torchrl_skills import keys  # noqa: E402
from torchrl_skills.data import DemoDataset  # noqa: E402
from torchrl_skills.utils import distributed, seed_everything  # noqa: E402
from torchrl_skills.utils.training import OptimConfig, fit_model  # noqa: E402


class _Recording:
    """An EpisodeLoader wrapper that records which episodes this rank trained on."""

    def __init__(self, loader, seen):
        self.loader, self.seen = loader, seen

    def set_epoch(self, epoch):
        self.loader.set_epoch(epoch)

    def set_shard(self, rank, world_size):
        self.loader.set_shard(rank, world_size)

    def __iter__(self):
        for batch in self.loader:
            self.seen += batch[keys.EPISODE][:, 0].tolist()
            yield batch


def bc_step(out: Path, name: str, ddp: bool) -> None:
    from torchrl_skills.modules.bc import BCModelConfig, make_bc_model
    from torchrl_skills.objectives.bc import SequenceBCLoss

    seed_everything(0)
    ds = DemoDataset.open(out / "demos")
    cfg = BCModelConfig(image_keys=(), state_dim=9, object_state_dim=4, num_tasks=1, task_embed_dim=4,
                        lstm_hidden=16, head_hidden=(16,), n_components=1)
    actor = make_bc_model(cfg)
    loss = SequenceBCLoss(actor, gripper_dim=-1)
    seen: list = []
    loader = _Recording(ds.episode_loader(4, shuffle=True, seed=3), seen)
    wrap = distributed.wrap_ddp
    if not ddp:  # the broken version: each rank steps on its own gradient
        distributed.wrap_ddp = lambda module, device=None: module
    try:
        fit_model(loss, actor, loader, OptimConfig(epochs=1, lr=1e-2), out / name, kind="bc", model_config=cfg)
    finally:
        distributed.wrap_ddp = wrap
    (out / name).mkdir(parents=True, exist_ok=True)
    (out / name / f"episodes_rank{distributed.rank()}.json").write_text(json.dumps(seen))
    torch.save(actor.state_dict(), out / name / f"weights_rank{distributed.rank()}.pt")


def skills(out: Path, run: str, epochs: int, kill_at: int | None) -> None:
    from torchrl_skills.modules.skills import make_skill_model
    from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss
    from torchrl_skills.recipes.pretrain_skills import _smoke_model

    seed_everything(0)
    ds = DemoDataset.open(out / "demos")
    cfg = _smoke_model(num_tasks=4)
    model = make_skill_model(cfg)
    loss = ParameterizedSkillLoss.from_model(model, z_noise_std=0.3)
    loader = ds.episode_loader(4, shuffle=True, seed=5)

    def hook(epoch, metrics):
        if kill_at is not None and epoch == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)  # a real kill, after this epoch's checkpoint
        return {}

    res = fit_model(loss, model, loader, OptimConfig(epochs=epochs, lr=1e-2, checkpoint_every=1), out / run,
                    kind="skills", model_config=cfg, on_epoch_end=hook)
    if distributed.is_main():
        (out / run / "result.json").write_text(json.dumps({"resumed_from": res["resumed_from"], "epoch": res["epoch"],
                                                          "history": res["history"]}))


def encoder(out: Path, run: str, steps: int, kill_at: int | None) -> None:
    import torchrl_skills.utils.checkpoint as checkpoint
    from torchrl_skills.studies.pretraining import pretrain_encoder

    seen: list = []
    window_buffer = DemoDataset.window_buffer

    def recording(self, *args, **kwargs):  # the first buffer built is the training one
        seen.append(self.episode_ids)
        return window_buffer(self, *args, **kwargs)

    save = checkpoint.save_checkpoint

    def save_then_kill(path, *args, **kwargs):
        out_path = save(path, *args, **kwargs)
        if kill_at is not None and kwargs.get("step") == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return out_path

    DemoDataset.window_buffer, checkpoint.save_checkpoint = recording, save_then_kill
    enc, info = pretrain_encoder("vae", DemoDataset.open(out / "videos"), out / run / "enc.pt", image_size=16,
                                 widths=(8, 16), blocks_per_stage=1, latent_dim=16, steps=steps, batch_frames=8,
                                 seed=0, eval_every=2, val_fraction=0.25)
    r = distributed.rank()
    (out / run / f"episodes_rank{r}.json").write_text(json.dumps({"train": seen[0], "steps": info["steps"],
                                                                   "curve": info["curve"]}))
    torch.save({k: v.detach() for k, v in enc.named_parameters()}, out / run / f"weights_rank{r}.pt")  # BN stats are per rank


if __name__ == "__main__":
    if os.environ.get("DDP_WORKER_BREAK") == "ddp":
        distributed.wrap_ddp = lambda module, device=None: module
    if os.environ.get("DDP_WORKER_BREAK") == "rng":
        import torchrl_skills.training.loop as _training

        _training.set_rng_state = lambda state: None
    mode, out = sys.argv[1], Path(sys.argv[2])
    if mode == "step":
        bc_step(out, "ddp" if distributed.world_size() > 1 else "single", ddp=True)
        if distributed.world_size() > 1:
            bc_step(out, "no_ddp", ddp=False)
    elif mode == "skills":
        for run in sys.argv[3].split(","):  # several runs one after the other, in one launch
            skills(out, run, int(sys.argv[4]), int(sys.argv[5]) if len(sys.argv) > 5 else None)
    elif mode == "encoder":
        encoder(out, sys.argv[3], int(sys.argv[4]), int(sys.argv[5]) if len(sys.argv) > 5 else None)
    distributed.shutdown()
