"""Encoder pretraining for the study: one FitVid encoder per (shift magnitude, objective, encoder seed), resumable."""
from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_skills.studies.frames import encode_frames, load_steps  # noqa: F401 (re-exported)
from torchrl_skills.utils.run import progress

log = logging.getLogger(__name__)

__all__ = ["OBJECTIVES", "REFERENCES", "MODES", "load_steps", "encode_frames", "make_pretraining_loss",
           "pretrain_encoder", "plot_pretraining_curve", "select_encoder_by_probe", "probe_mse", "encoder_information"]

#: Pretraining objectives of the study (Paper B §3 and §5.1).
OBJECTIVES = ("vae", "fp", "fp_action", "tcn")
#: Reference policies (Paper B §4): BC on ground-truth state (the oracle), BC on a frozen randomly initialised CNN,
#: and BC training a CNN end to end from a random init (scratch).
REFERENCES = ("state", "random_cnn", "scratch_cnn")
#: Adaptation modes of pretrained encoders (Paper B §3, §5.2).
MODES = ("frozen", "lpft", "finetune")


def make_pretraining_loss(objective: str, encoder: nn.Module, *, image_size: int, widths: Sequence[int],
                          blocks_per_stage: int, latent_dim: int, action_dim: int, horizon: int = 5, beta: float = 1e-6):
    """The LossModule of a pretraining objective, with a fresh FitVid decoder where it needs one.

    Args:
        objective: one of :data:`OBJECTIVES`: ``"vae"`` (β-VAE reconstruction), ``"fp"`` (forward prediction of
            frame t + ``horizon``), ``"fp_action"`` (the same, action-conditioned), ``"tcn"`` (time-contrastive InfoNCE).
        encoder: a variational :class:`~torchrl_skills.modules.FitVidEncoder` (TCN uses its mean).

    Raises:
        ValueError: an unknown objective.
    """
    from torchrl_skills.modules import FitVidDecoder
    from torchrl_skills.objectives import BetaVAELoss, ForwardPredictionLoss, TCNLoss

    dec = dict(latent_dim=latent_dim, image_size=image_size, widths=tuple(widths), blocks_per_stage=blocks_per_stage)
    if objective == "vae":
        return BetaVAELoss(encoder, FitVidDecoder(**dec), beta=beta)
    if objective == "fp":
        return ForwardPredictionLoss(encoder, FitVidDecoder(**dec), horizon=horizon, beta=beta)
    if objective == "fp_action":
        return ForwardPredictionLoss(encoder, FitVidDecoder(**dec, cond_dim=horizon * action_dim), horizon=horizon,
                                     condition_on_actions=True, beta=beta)
    if objective == "tcn":
        return TCNLoss(encoder)
    raise ValueError(f"unknown pretraining objective {objective!r}; valid: {list(OBJECTIVES)}")


def _window_shape(objective: str, batch_frames: int, horizon: int, video_len: int) -> tuple[int, int]:
    """(windows per batch, window length) so that about ``batch_frames`` frames are encoded per step."""
    if objective == "vae":
        return batch_frames, 1
    if objective in ("fp", "fp_action"):
        return max(1, batch_frames // horizon), 2 * horizon
    return max(2, batch_frames // 4), max(3, video_len)  # tcn: 4 frames per video, whole videos


def pretrain_encoder(
    objective: str,
    dataset,
    ckpt_path: str | os.PathLike,
    *,
    image_size: int,
    widths: Sequence[int],
    blocks_per_stage: int,
    latent_dim: int,
    steps: int,
    batch_frames: int,
    lr: float = 1e-3,
    horizon: int = 5,
    beta: float = 1e-6,
    seed: int = 0,
    checkpoint_every: int | None = None,
    val_fraction: float = 0.1,
    eval_every: int | None = None,
    val_batches: int = 4,
    patience: int | None = None,
    min_delta: float = 0.01,
    num_candidates: int = 4,
    figure: bool = True,
    desc: str = "pretrain",
    device: str | torch.device = "cpu",
) -> tuple[nn.Module, dict]:
    """Pretrain a FitVid encoder on a video dataset with one objective until its validation loss levels off.

    The videos are split by episode (``val_fraction`` held out). Every ``eval_every`` steps the objective is measured
    on ``val_batches`` fixed held-out batches and the encoder is snapshotted. Training stops at ``steps`` or, with
    ``patience``, once the validation loss has not improved by a relative ``min_delta`` over ``patience``
    evaluations ("levelled off"). The last ``num_candidates`` snapshots (evenly thinned over the run, the final one
    always included) are kept as *candidates*: Paper B (A.2) picks the encoder checkpoint with a frozen probe on a
    downstream task, which the study does with :func:`select_encoder_by_probe`. The loss curves go to
    ``<ckpt_path stem>_curve.png``.

    Resumable: the checkpoint at ``ckpt_path`` holds model, optimizer, RNG, the curves and the candidates; a
    finished one (``done: True``) is loaded instead of training again, a partial one resumes at its step.

    Under torchrun (:mod:`torchrl_skills.utils.distributed`) every rank calls it: the training videos are split
    into disjoint per-rank shards, each rank samples ``1/N`` of the step's windows from its own shard, the loss runs
    in DDP (gradients averaged), rank 0 measures the held-out loss (and shares it, so every rank stops at the same
    step) and alone writes the checkpoint (with every rank's RNG state) and the figure. TCN's negatives come from
    the videos of the rank's own windows.

    Args:
        objective: one of :data:`OBJECTIVES`.
        dataset: a :class:`~torchrl_skills.data.DemoDataset` of videos (actions are read by ``"fp_action"`` only).
        ckpt_path: the checkpoint file.

    Keyword Args:
        image_size, widths, blocks_per_stage, latent_dim: the FitVid encoder/decoder sizes.
        steps: the most gradient steps.
        batch_frames: frames encoded per step (Paper B: twice the episode length).
        lr: Adam learning rate (Paper B A.1: 1e-3).
        horizon: forward-prediction offset n (Paper B: 5).
        beta: β-VAE KL weight.
        seed: seeds the init, the split and the sampler.
        checkpoint_every: steps between checkpoints (default: ``eval_every``).
        val_fraction: share of the videos held out for the validation loss (at least one; none with one video).
        eval_every: steps between validation evaluations and snapshots (default: a tenth of ``steps``).
        val_batches: held-out batches per evaluation (drawn once, the same at every evaluation).
        patience: evaluations without improvement before stopping (``None``: run all ``steps``).
        min_delta: the relative improvement that counts.
        num_candidates: snapshots kept for the probe selection.
        figure: write the loss-curve PNG.
        desc: progress bar label.
        device: where the encoder trains (``"cuda"``: under torchrun each rank's GPU); videos cross as uint8.

    Returns:
        ``(encoder, info)``: the final encoder in eval mode and ``{"final_loss", "steps", "wall_s", "loaded",
        "stopped_early", "curve", "candidates", "figure"}``; ``curve`` is ``[[step, train_loss, val_loss], ...]``
        and ``candidates`` maps a step to its encoder ``state_dict``.
    """
    from torchrl_skills import keys
    from torchrl_skills.modules import FitVidEncoder
    from torchrl_skills.utils import distributed
    from torchrl_skills.utils.checkpoint import check_device, load_checkpoint, save_checkpoint, set_rng_state
    from torchrl_skills.utils.run import seed_everything
    from torchrl_skills.training import sum_losses

    if steps < 1:
        raise ValueError(f"pretraining steps must be >= 1, got {steps}")
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if patience is not None and patience < 1:
        raise ValueError(f"patience must be >= 1 or None, got {patience}")
    check_device(device)  # a CUDA device on a machine without one: a one-line ValueError that names it
    world = distributed.init_distributed(device)  # 1 outside torchrun
    device = distributed.device_for_rank(device)
    main = distributed.is_main()
    seed_everything(seed)
    encoder = FitVidEncoder(image_size=image_size, widths=tuple(widths), blocks_per_stage=blocks_per_stage,
                            latent_dim=latent_dim, variational=True)
    action_dim = int(dataset.td[keys.ACTION].shape[-1])
    loss = make_pretraining_loss(objective, encoder, image_size=image_size, widths=widths,
                                 blocks_per_stage=blocks_per_stage, latent_dim=latent_dim, action_dim=action_dim,
                                 horizon=horizon, beta=beta).to(device)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    ckpt_path = Path(ckpt_path)
    fig_path = ckpt_path.with_name(ckpt_path.stem + "_curve.png")
    start, history, curve, candidates = 0, [], [], {}
    state = None
    if ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, {"loss": loss}, {"optim": optim}, map_location=device)
        start, history = int(state["step"]), list(state.get("history", []))
        curve, candidates = list(state.get("curve", [])), dict(state.get("candidates", {}))
        if state.get("done"):
            encoder.eval()
            return encoder, {"final_loss": history[-1] if history else math.nan, "steps": start, "wall_s": 0.0,
                             "loaded": True, "stopped_early": bool(state.get("stopped_early")), "curve": curve,
                             "candidates": candidates, "figure": str(fig_path) if fig_path.is_file() else None}
    rng_ranks = (state or {}).get("rng_ranks")
    if world > 1 and rng_ranks is not None and len(rng_ranks) == world:
        set_rng_state(rng_ranks[distributed.rank()])
    elif world > 1:
        distributed.seed_rank_streams()
    n_val = 0 if dataset.num_episodes < 2 or val_fraction == 0 else max(1, round(val_fraction * dataset.num_episodes))
    train_ds, val_ds = dataset.split(n_val / dataset.num_episodes, seed=seed) if n_val else (dataset, None)
    video_len = int(max(dataset.episode_lengths))
    n_win, win_len = _window_shape(objective, batch_frames, horizon, video_len)
    pad = objective != "fp" and objective != "fp_action"

    def buffer_of(ds, s, n=n_win):
        return ds.window_buffer(batch_size=n, slice_len=min(win_len, video_len) if pad else win_len,
                                pad=pad, seed=s)

    if world > 1:  # each rank its own videos and its share of the step's windows
        shard = distributed.shard_batches(train_ds.episode_ids, train_ds.num_episodes, distributed.rank(), world)[0]
        local_win = max(2 if objective == "tcn" else 1, n_win // world)
        buffer = buffer_of(train_ds.select(shard), seed + start + 7919 * distributed.rank(), local_win)
    else:
        buffer = buffer_of(train_ds, seed + start)
    forward = distributed.wrap_ddp(loss, device)
    val_buffer = buffer_of(val_ds, seed + 10_000) if val_ds else None
    val_set = [val_buffer.sample() for _ in range(val_batches)] if val_buffer is not None else []
    eval_every = eval_every or max(1, steps // 10)
    every = checkpoint_every or eval_every

    def validate() -> float:
        if not main:  # rank 0 measures; every rank gets its value (and so stops at the same step)
            return distributed.broadcast_object(None)
        if not val_set:
            return distributed.broadcast_object(math.nan)
        was = loss.training
        loss.eval()
        with torch.no_grad():
            value = sum(float(sum_losses(loss(b.to(device)))) for b in val_set) / len(val_set)
        loss.train(was)
        return distributed.broadcast_object(value)

    def levelled_off() -> bool:
        vals = [c[2] for c in curve if math.isfinite(c[2])]
        if patience is None or len(vals) <= patience:
            return False
        best_before = min(vals[:-patience])
        return min(vals[-patience:]) > best_before - min_delta * abs(best_before)

    t0 = time.perf_counter()
    loss.train()
    bar = progress(range(start, steps), total=steps - start, desc=desc)
    running = history[-1] if history else None
    stopped_early = False
    for step in bar:
        batch = buffer.sample()
        if device.type == "cuda":  # uint8 frames cross as uint8 (the encoder makes floats), from pinned memory
            batch = batch.pin_memory().to(device, non_blocking=True)
        out = forward(batch)
        total = sum_losses(out)
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        value = float(total.detach())
        running = value if running is None else 0.95 * running + 0.05 * value
        if step % 10 == 0:
            bar.set_postfix(loss=f"{running:.4f}", val=f"{curve[-1][2]:.4f}" if curve else "-")
            history.append(running)
        done_steps = step + 1
        evaluated = done_steps % eval_every == 0 or done_steps == steps
        if evaluated:
            curve.append([done_steps, distributed.all_reduce_mean({"train": running})["train"], validate()])
            candidates[done_steps] = {k: v.detach().clone() for k, v in encoder.state_dict().items()}
            candidates = _thin_candidates(candidates, num_candidates)
            stopped_early = done_steps < steps and levelled_off()
        finished = done_steps == steps or stopped_early
        if done_steps % every == 0 or finished:
            rngs = distributed.gather_rng_states()
            if main:
                save_checkpoint(ckpt_path, {"loss": loss}, {"optim": optim}, step=done_steps, history=history,
                                curve=curve, candidates=candidates, done=finished, stopped_early=stopped_early,
                                objective=objective, **({"rng_ranks": rngs} if rngs is not None else {}))
        if stopped_early:
            log.info("%s: validation loss levelled off at step %d (patience %s)", desc, done_steps, patience)
            break
    encoder.eval()
    fig = str(plot_pretraining_curve(curve, fig_path, title=desc)) if figure and curve and main else None
    return encoder, {"final_loss": running, "steps": curve[-1][0] if curve else start, "wall_s": time.perf_counter() - t0,
                     "loaded": False, "stopped_early": stopped_early, "curve": curve, "candidates": candidates,
                     "figure": fig}


def _thin_candidates(candidates: dict, keep: int) -> dict:
    """At most ``keep`` snapshots, evenly spread over the steps seen so far; the newest is always kept."""
    steps = sorted(candidates)
    if len(steps) <= keep:
        return candidates
    last = steps[-1]
    targets = [last * (i + 1) / keep for i in range(keep)]
    chosen = {min(steps, key=lambda s: abs(s - t)) for t in targets} | {last}
    return {s: candidates[s] for s in steps if s in chosen}


def plot_pretraining_curve(curve: Sequence[Sequence[float]], path: str | os.PathLike, *, title: str = "") -> Path:
    """Training (smoothed) and held-out loss against step, one PNG per encoder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(4.5, 3))
    xs = [c[0] for c in curve]
    ax.plot(xs, [c[1] for c in curve], "o-", ms=3, label="train (EMA)")
    if any(math.isfinite(c[2]) for c in curve):
        ax.plot(xs, [c[2] for c in curve], "s-", ms=3, label="held-out videos")
    ax.set_xlabel("step")
    ax.set_ylabel("pretraining loss")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def select_encoder_by_probe(encoder: nn.Module, candidates: Mapping[int, dict], train: TensorDictBase,
                            val: TensorDictBase, *, steps: int = 300, batch_size: int = 64,
                            hidden: Sequence[int] = (256, 256), seed: int = 0) -> dict:
    """Load into ``encoder`` the candidate snapshot whose frozen probe has the lowest held-out action MSE (A.2).

    Each candidate gets the same frozen BC probe (:func:`~torchrl_skills.studies.bc.train_bc_policy`, mode
    ``"frozen"``) on ``train`` demos, scored on ``val``.

    Returns:
        ``{"step", "probe_mse", "probe_mse_by_step"}`` of the chosen snapshot (``encoder`` now holds it).
    """
    from torchrl_skills.studies.bc import train_bc_policy

    if not candidates:
        raise ValueError("no candidate snapshots to select from (was the encoder pretrained with this version?)")
    scores = {}
    for step in sorted(candidates):
        encoder.load_state_dict(candidates[step])
        scores[int(step)] = train_bc_policy("frozen", train, val, encoder=encoder, hidden=hidden, steps=steps,
                                            batch_size=batch_size, num_checkpoints=2, seed=seed)["val_mse"]
    best = min(scores, key=scores.get)
    encoder.load_state_dict(candidates[best])
    encoder.eval()
    return {"step": best, "probe_mse": scores[best], "probe_mse_by_step": scores}


def probe_mse(encoder: nn.Module, train: TensorDictBase, val: TensorDictBase, *, steps: int = 300,
              batch_size: int = 64, hidden: Sequence[int] = (256, 256), seed: int = 0) -> float:
    """Held-out action MSE of a frozen BC probe on ``encoder`` (the yardstick of :func:`select_encoder_by_probe`)."""
    from torchrl_skills.studies.bc import train_bc_policy

    return train_bc_policy("frozen", train, val, encoder=encoder, hidden=hidden, steps=steps, batch_size=batch_size,
                           num_checkpoints=2, seed=seed)["val_mse"]


@torch.no_grad()
def encoder_information(encoder: nn.Module, images: torch.Tensor, *, batch_size: int = 256,
                        active_threshold: float = 0.01) -> dict:
    """How much a variational encoder's posterior says about the frames ``images`` ``[N, C, H, W]``:

    * ``kl_nats_per_frame``: the mean over frames of KL(q(z | I) || N(0, I)) = 0.5 Σ_d (σ² + μ² − 1 − log σ²), in
      nats (what the β-VAE term prices; a posterior that carries little keeps it near 0);
    * ``active_dims``: the latent dimensions whose posterior mean varies across frames by more than
      ``active_threshold`` (Burda et al.'s active units, Cov_I[E_q(z_d | I)] > 0.01), out of ``latent_dim``.

    An encoder without a ``posterior`` (a deterministic one) gives NaN KL and counts active dimensions of its output.

    Examples:
        >>> from torchrl_skills.modules import FitVidEncoder, FITVID_PRESETS
        >>> enc = FitVidEncoder(**FITVID_PRESETS["smoke"], image_size=32, variational=True)
        >>> out = encoder_information(enc, torch.rand(6, 3, 32, 32))
        >>> sorted(out), out["latent_dim"] == enc.latent_dim
        (['active_dims', 'kl_nats_per_frame', 'latent_dim'], True)
    """
    modes = [(m, m.training) for m in encoder.modules()]
    encoder.eval()
    try:
        locs, kls = [], []
        for i in range(0, images.shape[0], batch_size):
            x = images[i:i + batch_size]
            if x.dtype == torch.uint8:
                x = x.float() / 255.0
            if hasattr(encoder, "posterior") and getattr(encoder, "variational", True):
                loc, scale = encoder.posterior(x)
                var = scale.pow(2)
                kls.append(0.5 * (var + loc.pow(2) - 1 - var.clamp_min(1e-12).log()).sum(-1))
            else:
                loc = encoder(x)
            locs.append(loc.float())
        loc = torch.cat(locs, 0)
        active = int((loc.var(0, unbiased=False) > active_threshold).sum()) if loc.shape[0] > 1 else 0
        kl = float(torch.cat(kls).mean()) if kls else math.nan
    finally:
        for m, training in modes:
            m.training = training
    return {"kl_nats_per_frame": kl, "active_dims": active, "latent_dim": int(loc.shape[-1])}
