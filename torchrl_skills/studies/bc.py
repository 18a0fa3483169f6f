"""Downstream behaviour cloning of the study: frozen, LP-FT, finetune and the two references; offline selection."""
from __future__ import annotations

import logging
import math
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn


log = logging.getLogger(__name__)

from torchrl_skills.studies.frames import encode_frames

__all__ = ["train_bc_policy", "StandardizedHead", "UnbatchedImages", "make_eval_policy", "evaluate_policy"]

def _policy_inputs(mode: str, latent_key, state_key, object_state_key) -> list:
    return [object_state_key, state_key] if mode == "state" else [latent_key, state_key]


def _val_mse(head: nn.Module, inputs: Sequence[torch.Tensor], action: torch.Tensor) -> float:
    """Mean squared error of the Gaussian mean against the expert actions (Paper B A.2's selection metric)."""
    was = head.training
    head.eval()
    with torch.no_grad():
        loc, _ = head(*inputs)
    head.train(was)
    return float((loc - action).pow(2).sum(-1).mean())


def _batchnorm_eval(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


class StandardizedHead(nn.Module):
    """A policy head whose concatenated inputs are standardised with fixed statistics of the training demos.

    ``forward(*inputs) = head((cat(inputs) - mean) / std)``; ``mean`` / ``std`` are buffers (saved, never trained).
    A feature that is constant in the training demos (std < 1e-6: an empty object slot, a fixed quaternion
    component) is only centred (std 1), as scikit-learn's ``StandardScaler`` does. Dividing it by a clamped 1e-6
    instead blew a 1e-3 difference at test time up to 1e3: on robosuite Lift one such object-state dimension made
    the state reference's held-out MSE 600-5000 and its success 0.

    Examples:
        >>> from torchrl_skills.modules import GaussianMLP
        >>> head = StandardizedHead(GaussianMLP(3, 2, num_cells=(8,)), torch.zeros(3), torch.ones(3))
        >>> [t.shape for t in head(torch.randn(5, 1), torch.randn(5, 2))]
        [torch.Size([5, 2]), torch.Size([5, 2])]
    """

    def __init__(self, head: nn.Module, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.head = head
        self.register_buffer("mean", mean.detach().clone().float())
        std = std.detach().clone().float()
        self.register_buffer("std", torch.where(std < 1e-6, torch.ones_like(std), std))

    def forward(self, *inputs: torch.Tensor):
        x = torch.cat([i.to(self.mean.dtype) for i in inputs], -1) if len(inputs) > 1 else inputs[0]
        return self.head((x - self.mean) / self.std)


def train_bc_policy(
    mode: str,
    train: TensorDictBase,
    val: TensorDictBase,
    *,
    encoder: nn.Module | None,
    hidden: Sequence[int],
    steps: int,
    batch_size: int,
    finetune_steps: int | None = None,
    finetune_batch_size: int | None = None,
    lr_probe: float = 1e-3,
    lr_finetune: float = 1e-4,
    num_checkpoints: int = 4,
    standardize: bool = True,
    batchnorm_eval: bool = True,
    warmup_fraction: float = 0.25,
    seed: int = 0,
    image_key=None,
    state_key=None,
    object_state_key=None,
    action_key=None,
) -> dict:
    """Train one BC policy ``a = π([q(I), s])`` (Gaussian MLP head) in one adaptation mode; keep its best checkpoint.

    Schedules (see :mod:`torchrl_skills.adaptation.lpft`; "head phase" = ``steps`` steps of the head alone at
    ``lr_probe`` on latents computed once by the frozen encoder, batches of ``batch_size``; "finetune phase" =
    ``finetune_steps`` steps of head and encoder at ``lr_finetune``, images through the encoder, batches of
    ``finetune_batch_size``). LP-FT follows Kumar et al. (2022) and Paper B A.1: the probe trains the head on the
    frozen encoder, then everything trains from the probe's head at the finetuning rate, with the same batch size
    in both phases and a finetuning budget at least the probe's (the defaults: ``finetune_steps = steps``,
    ``finetune_batch_size = batch_size``):

    * ``"frozen"``: head phase; ``"state"``: head phase on ``[object_state; state]`` (no encoder);
    * ``"lpft"``: head phase (the linear probe), then the finetune phase;
    * ``"finetune"``: the finetune phase alone;
    * ``"random"``: ``"lpft"``'s schedule from the randomly initialised ``encoder`` passed in (the random-CNN
      reference gets the same optimisation budget as the pretrained LP-FT cells, so only pretraining differs).

    Encoders are copied, never changed in place. The held-out action MSE on ``val`` is measured at
    ``num_checkpoints`` evenly spaced steps of *each* phase that runs, so selection covers the whole run, the probe
    phase included (Paper B A.2's offline selection), and the checkpoint with the lowest one is kept; the result
    records which phase it came from.

    Args:
        mode: one of ``"frozen"``, ``"lpft"``, ``"finetune"``, ``"state"``, ``"random"``.
        train: in-memory demo steps with image, state, object state and action entries.
        val: held-out validation steps, same entries.

    Keyword Args:
        encoder: the (pretrained or random) encoder; ``None`` for ``"state"``.
        hidden: the head's hidden sizes (Paper B: 4 × 2048).
        steps: head-phase steps.
        batch_size: head-phase batch (Paper B: 8 × the episode length).
        finetune_steps: finetune-phase steps (default: ``steps``, the probe's budget).
        finetune_batch_size: finetune-phase batch (default: ``batch_size``, the probe's).
        lr_probe, lr_finetune: Adam rates (Paper B: 1e-3 head-only / state, 1e-4 finetuning).
        num_checkpoints: checkpoints compared by held-out MSE.
        standardize: standardise the head's inputs with the training demos' mean / std (of the latents of the
            encoder as given, and of the states); without it the unscaled MetaWorld states train the oracle slowly.
        batchnorm_eval: keep the encoder's batch norms on their (pretraining) running statistics while it is
            finetuned. Switching them to batch statistics of small, correlated demo batches at the start of LP-FT's
            finetune phase shifted the latents so much that the held-out MSE rose tenfold (0.027 -> 0.23-0.30)
            and success fell from 1.0 to 0 in our cpu runs.
        warmup_fraction: the finetune phase's learning rates rise linearly over this share of its steps. Adam's
            first steps move every encoder weight by about the full rate, which wrecked the probe's solution.
        seed: seeds the init and the batches.
        image_key, state_key, object_state_key, action_key: entry names (defaults from :mod:`torchrl_skills.keys`).

    Returns:
        ``{"head", "encoder", "val_mse", "best_step", "best_phase", "probe_val_mse", "val_curve", "train_loss",
        "mode", "seed", "in_keys"}``: the best checkpoint's head and encoder (copies; ``encoder`` is ``None`` for
        ``"state"``), its held-out MSE, the step it was taken at and its phase (``"head"``: head-only training,
        i.e. frozen, state or LP-FT's probe; ``"finetune"``: the encoder trained too), the held-out MSE at the end
        of the head phase (``nan`` without one) and every candidate as ``[step, phase, mse]``.
    """
    import copy

    from torchrl_skills import keys
    from torchrl_skills.adaptation.lpft import make_optimizer
    from torchrl_skills.modules import GaussianMLP, make_gaussian_policy
    from torchrl_skills.objectives import GaussianBCLoss
    from torchrl_skills.utils.run import seed_everything

    image_key = image_key or keys.IMAGE
    state_key = state_key or keys.STATE
    object_state_key = object_state_key or keys.OBJECT_STATE
    action_key = action_key or keys.ACTION
    latent_key = keys.LATENT
    if mode not in ("frozen", "lpft", "finetune", "state", "random"):
        raise ValueError(f"unknown BC mode {mode!r}; valid: frozen, lpft, finetune, state, random")
    if (mode == "state") != (encoder is None):
        raise ValueError(f"mode {mode!r}: pass encoder=None exactly for mode='state'")
    finetune_steps = int(steps) if finetune_steps is None else int(finetune_steps)
    finetune_batch_size = int(batch_size) if finetune_batch_size is None else int(finetune_batch_size)
    head_steps = 0 if mode == "finetune" else int(steps)
    ft_steps = int(finetune_steps) if mode in ("lpft", "finetune", "random") else 0
    if head_steps + ft_steps < 1 or steps < 0 or finetune_steps < 0:
        raise ValueError(f"mode {mode!r} needs steps >= 1 (head) / finetune_steps >= 1; got {steps}, {finetune_steps}")
    seed_everything(seed)
    gen = torch.Generator().manual_seed(seed)
    enc = copy.deepcopy(encoder) if encoder is not None else None
    in_keys = _policy_inputs(mode, latent_key, state_key, object_state_key)
    action_dim = int(train[action_key].shape[-1])
    if mode == "state":
        in_dim = int(train[object_state_key].shape[-1] + train[state_key].shape[-1])
    else:
        in_dim = int(enc.latent_dim + train[state_key].shape[-1])
    head = GaussianMLP(in_dim, action_dim, num_cells=tuple(hidden))
    if mode != "state" and head_steps:  # latents of the (still frozen) encoder, computed once
        train_lat = encode_frames(enc, train[image_key])
        val_lat = encode_frames(enc, val[image_key])
    if standardize:
        if mode == "state":
            x = torch.cat([train[object_state_key], train[state_key]], -1)
        else:
            lat = train_lat if head_steps else encode_frames(enc, train[image_key])
            x = torch.cat([lat, train[state_key].to(lat.dtype)], -1)
        head = StandardizedHead(head, x.mean(0), x.std(0))
    two_phase = mode in ("lpft", "random") and head_steps > 0 and ft_steps > 0
    if mode in ("lpft", "random"):
        sched_mode = "lpft" if two_phase else ("frozen" if ft_steps == 0 else "finetune")
    else:
        sched_mode = mode
    sched = make_optimizer(sched_mode, enc, head, lp_epochs=1 if sched_mode == "lpft" else None, lr_probe=lr_probe,
                           lr_finetune=lr_finetune)
    head_loss = GaussianBCLoss(make_gaussian_policy(head, obs_keys=in_keys))
    full_loss = GaussianBCLoss(make_gaussian_policy(head, encoder=enc, obs_keys=in_keys, image_key=image_key)) \
        if ft_steps else None
    n = train.batch_size[0]
    total = head_steps + ft_steps
    if ft_steps and not two_phase and batchnorm_eval:
        _batchnorm_eval(enc)

    def val_error(finetuning: bool) -> float:
        if mode == "state":
            inputs = [val[object_state_key], val[state_key]]
        elif finetuning:
            inputs = [encode_frames(enc, val[image_key]), val[state_key]]
        else:
            inputs = [val_lat, val[state_key]]
        return _val_mse(head, inputs, val[action_key])

    check_at = set()
    for start, span in ((0, head_steps), (head_steps, ft_steps)):  # evenly over each phase: the whole run competes
        if span:
            check_at |= {start + max(1, round(span * (i + 1) / num_checkpoints)) for i in range(num_checkpoints)}
    warmup = max(1, round(warmup_fraction * ft_steps)) if ft_steps else 0
    base_lrs = None
    best = {"val_mse": math.inf, "best_step": None, "best_phase": None, "head": None, "encoder": None}
    curve, probe_mse = [], math.nan
    losses = []
    head.train()
    for step in range(1, total + 1):
        finetuning = step > head_steps
        if finetuning and warmup:
            if base_lrs is None:
                base_lrs = [g["lr"] for g in sched.optimizer.param_groups]
            k = step - head_steps
            for g, lr in zip(sched.optimizer.param_groups, base_lrs):
                g["lr"] = lr * min(1.0, k / warmup)
        idx = torch.randint(n, (finetune_batch_size if finetuning else batch_size,), generator=gen)
        if mode == "state":
            out = head_loss(train[idx].select(object_state_key, state_key, action_key))
        elif finetuning:
            out = full_loss(train[idx].select(image_key, state_key, action_key))
        else:
            batch = train[idx].select(state_key, action_key)
            batch.set(latent_key, train_lat[idx])
            out = head_loss(batch)
        sched.optimizer.zero_grad(set_to_none=True)
        out["loss_bc"].backward()
        sched.optimizer.step()
        losses.append(float(out["loss_bc"].detach()))
        if two_phase and step == head_steps:
            sched.step_epoch()  # linear probe done: finetune everything
            if batchnorm_eval:
                _batchnorm_eval(enc)
        if step in check_at:
            err = val_error(finetuning)
            phase = "finetune" if finetuning else "head"
            curve.append([step, phase, err])
            if step == head_steps:
                probe_mse = err
            if err < best["val_mse"]:
                best = {"val_mse": err, "best_step": step, "best_phase": phase, "head": copy.deepcopy(head.state_dict()),
                        "encoder": copy.deepcopy(enc.state_dict()) if enc is not None else None}
    head.load_state_dict(best["head"])
    if enc is not None:
        enc.load_state_dict(best["encoder"])
        enc.eval()
    head.eval()
    return {"head": head, "encoder": enc, "val_mse": best["val_mse"], "best_step": best["best_step"],
            "best_phase": best["best_phase"], "probe_val_mse": probe_mse, "val_curve": curve,
            "train_loss": sum(losses[-20:]) / len(losses[-20:]), "mode": mode, "seed": seed, "in_keys": in_keys}


class UnbatchedImages(nn.Module):
    """Lets an image encoder take one unbatched image ``[C, H, W]`` (what an unbatched env emits) too.

    Examples:
        >>> enc = UnbatchedImages(nn.Sequential(nn.Flatten(-3), nn.Linear(12, 2)))
        >>> enc(torch.zeros(3, 2, 2)).shape, enc(torch.zeros(5, 3, 2, 2)).shape
        (torch.Size([2]), torch.Size([5, 2]))
    """

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim == 3:
            return self.encoder(image.unsqueeze(0)).squeeze(0)
        return self.encoder(image)


def make_eval_policy(result: Mapping[str, Any]) -> nn.Module:
    """The deployable actor of a :func:`train_bc_policy` result: ``[encoder] -> head``, reading the env's entries."""
    from torchrl_skills.modules import make_gaussian_policy

    enc = result["encoder"]
    enc = UnbatchedImages(enc) if enc is not None else None
    return make_gaussian_policy(result["head"], encoder=enc, obs_keys=result["in_keys"]).eval()


def evaluate_policy(policy: nn.Module, env, *, episodes: int, max_steps: int, seed: int,
                    seeding: str = "per_episode", deterministic: bool = True) -> dict:
    """Success rate of ``policy`` over ``episodes`` closed-loop episodes (``deterministic``: the Gaussian mean;
    otherwise sampled actions, as Paper B's Gaussian policy acts).

    ``env`` is a TorchRL env or a :class:`~torchrl_skills.evaluation.distributed.ShardedEvaluator` (several workers).
    ``seeding="per_episode"``: episode i starts from a seed of ``(seed, i)``, the same episodes on any number of
    workers; ``"chained"``: the env is seeded once and episode i starts where episode i - 1 left its RNG (what the
    study did before the sharded evaluation; a sharded evaluator cannot do it).
    """
    from torchrl_skills.evaluation.distributed import ShardedEvaluator, episode_seeds
    from torchrl_skills.evaluation.rollout import rollout_episodes

    if seeding not in ("per_episode", "chained"):
        raise ValueError(f"seeding must be 'per_episode' or 'chained', got {seeding!r}")
    if isinstance(env, ShardedEvaluator):
        if seeding != "per_episode":
            raise ValueError("a ShardedEvaluator seeds every episode by its index: use seeding='per_episode'")
        result = env.evaluate(policy, episodes, seed=seed, max_steps=max_steps, deterministic=deterministic)
    elif seeding == "per_episode":
        result = rollout_episodes(env, policy, episodes, max_steps=max_steps, deterministic=deterministic,
                                  episode_seeds=episode_seeds(seed, range(episodes)))
    else:
        result = rollout_episodes(env, policy, episodes, max_steps=max_steps, seed=seed, deterministic=deterministic)
    return {"success_rate": result.success_rate, "mean_length": result.mean_length,
            "successes": [bool(s) for s in result.success.tolist()], "faults": result.faults}


