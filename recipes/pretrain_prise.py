"""Pretrain PRISE (stages I and II) on multi-task demos: VQ action codes, then a BPE vocabulary over them.

``torchrl-skills pretrain-prise --preset cpu`` (reads ``runs/skills/demos``, written by ``collect-demos --preset cpu``)

Stage I trains :class:`~torchrl_skills.objectives.prise.PriseLoss` (VQ + decoder NLL + BYOL-style latent dynamics)
on whole padded episodes and writes ``<log.run_dir>/checkpoints/ckpt_<epoch>.pt`` every
``optim.checkpoint_every`` epochs, plus ``config.json``. Stage II runs at each of those epochs: every demo is
encoded as a code sequence and Hugging Face ``tokenizers`` learns a BPE vocabulary of them, saved to
``<run_dir>/tokenizers/tokenizer_<epoch>.json`` (the one that goes with ``ckpt_<epoch>.pt``; finetune-prise picks
it by ``pretrained_epoch``) and, after the last epoch, ``<run_dir>/tokenizer.json``. Re-running the same command
resumes from the last checkpoint.

Reference:
    Zheng et al., "PRISE: LLM-Style Sequence Compression for Learning Temporal Action Abstractions in Control",
    ICML 2024, §4 (stages I and II); code: github.com/FrankZheng2022/PRISE (cfgs/prise_config.yaml).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_skills.modules.prise import PriseModelConfig
from torchrl_skills.utils import make_logger
from torchrl_skills.utils.distributed import is_main
from torchrl_skills.training import (
    DataConfig, LogConfig, OptimConfig, check_task_ids, fit_model, open_demos, start_run, validation_loader,
)

log = logging.getLogger(__name__)


@dataclass
class PriseLossConfig:
    """Weights of PriseLoss (defaults: PRISE)."""

    horizon: int = 3
    """Steps of the latent forward model (PRISE nstep: 3)."""
    beta: float = 0.25
    """Commitment weight of the VQ term (0.25)."""
    decoder_weight: float = 0.01
    """Weight of the decoder NLL (PRISE's GMM loss coefficient: 0.01)."""
    dynamics_weight: float = 1.0
    """Weight of the dynamics term."""
    vq_weight: float = 1.0
    """Weight of the VQ term."""
    codebook_weight: float = 1.0
    """Weight of the codebook term inside the VQ term (VQ-VAE: 1; PRISE's code: 0.25 with beta=1)."""

    def __post_init__(self):
        if self.horizon < 0:
            raise ValueError(f"loss.horizon must be >= 0, got {self.horizon}")
        for name in ("beta", "decoder_weight", "dynamics_weight", "vq_weight", "codebook_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"loss.{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class BPEConfig:
    """Stage II: the BPE vocabulary over code sequences (defaults: PRISE)."""

    vocab_size: int = 200
    """Largest vocabulary, the C codes included (PRISE: 200)."""
    min_frequency: int = 5
    """Merge a pair only if it occurs at least this often (PRISE: 5)."""
    max_token_length: int = 20
    """Longest token, in codes (PRISE: 20)."""

    def __post_init__(self):
        if self.vocab_size < 1 or self.max_token_length < 1 or self.min_frequency < 0:
            raise ValueError(f"bpe: vocab_size and max_token_length must be >= 1 and min_frequency >= 0, got "
                             f"{self.vocab_size}, {self.max_token_length}, {self.min_frequency}")


@dataclass
class PretrainPriseConfig:
    """pretrain-prise: multi-task demos in, PRISE checkpoints and BPE tokenizers out."""

    data: DataConfig = field(default_factory=lambda: DataConfig(batch_size=8))
    """Demos (the pretraining tasks)."""
    model: PriseModelConfig = field(default_factory=PriseModelConfig)
    """Sizes and inputs of the PRISE networks."""
    loss: PriseLossConfig = field(default_factory=PriseLossConfig)
    """Stage I loss weights."""
    bpe: BPEConfig = field(default_factory=BPEConfig)
    """Stage II vocabulary."""
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-4))
    """Epochs, lr (PRISE: 1e-4), checkpoints, seed."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/prise/pretrain"))
    """Run directory and logger."""

    def __post_init__(self):
        if self.bpe.vocab_size < self.model.num_codes:
            raise ValueError(f"bpe.vocab_size={self.bpe.vocab_size} must be >= model.num_codes={self.model.num_codes}")


def _smoke_model(num_tasks: int = 4) -> PriseModelConfig:
    """The smoke presets' tiny PRISE model (state features, widths 16-32)."""
    return PriseModelConfig(
        image_keys=(), state_dim=9, object_state_dim=23, num_tasks=num_tasks, task_embed_dim=4, latent_dim=16, history=4,
        transformer_layers=1, transformer_heads=2, transformer_ff=32, hidden_dim=32, num_codes=10, decoder_hidden=(32,),
        n_components=1, min_scale=0.05, token_hidden=(32,),
    )


def _cpu_model(num_tasks: int = 4, object_state_dim: int = 23) -> PriseModelConfig:
    """The cpu presets' PRISE model (state features, widths 64-128, history 4)."""
    return PriseModelConfig(
        image_keys=(), state_dim=9, object_state_dim=object_state_dim, num_tasks=num_tasks, task_embed_dim=8,
        latent_dim=64, history=4, transformer_layers=2, transformer_heads=4, transformer_ff=128, hidden_dim=128,
        num_codes=10, decoder_hidden=(128,), n_components=1, min_scale=0.05, token_hidden=(128,),
    )


def smoke() -> PretrainPriseConfig:
    """Seconds: a tiny model, 2 epochs, a small vocabulary (tests point data.root at a synthetic dataset)."""
    return PretrainPriseConfig(
        data=DataConfig(root="runs/smoke/demos", batch_size=2), model=_smoke_model(4),
        loss=PriseLossConfig(decoder_weight=1.0), bpe=BPEConfig(vocab_size=40, min_frequency=2, max_token_length=8),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1),
        log=LogConfig(run_dir="runs/smoke/pretrain-prise", backend="none"),
    )


def cpu() -> PretrainPriseConfig:
    """Minutes on a 2-core CPU (the skills-pipeline cpu data): state features, D = 64, history 4, C = 10, 30 epochs.

    The decoder NLL weighs 1 (not PRISE's 0.01) so that the decoder fits in 30 small epochs."""
    return PretrainPriseConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=4,
                        tasks=["robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlaceMilk"]),
        model=_cpu_model(4, 23), loss=PriseLossConfig(decoder_weight=1.0),
        bpe=BPEConfig(vocab_size=200, min_frequency=5, max_token_length=20),
        optim=OptimConfig(epochs=30, lr=1e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1),
        log=LogConfig(run_dir="runs/prise/pretrain"),
    )


def paper() -> PretrainPriseConfig:
    """PRISE's sizes (GPU): two 128-px cameras with ResNet-18, D = 64, history 10, 4-layer transformer, C = 10,
    hidden 1024, vocabulary 200, lr 1e-4."""
    return PretrainPriseConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=8), model=PriseModelConfig(),
        optim=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        log=LogConfig(run_dir="runs/prise/pretrain"),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def tokenizer_path(run_dir: str | Path, epoch: int) -> Path:
    """``<run_dir>/tokenizers/tokenizer_<epoch:04d>.json``, the vocabulary learnt from ``ckpt_<epoch>.pt``'s codes."""
    return Path(run_dir) / "tokenizers" / f"tokenizer_{epoch:04d}.json"


def learn_vocabulary(model, ds, bpe: BPEConfig, path: Path) -> dict:
    """Stage II: encode every demo of ``ds`` with ``model``, learn the BPE vocabulary, save it to ``path``.

    Returns ``vocab_size``, ``mean_token_length`` (codes per token over the demos) and ``codes_used``.
    """
    from torchrl_skills.modules.prise import CodeTokenizer, demo_code_sequences

    seqs = demo_code_sequences(model, ds)
    tok = CodeTokenizer.train(seqs, num_codes=model.config.num_codes, vocab_size=bpe.vocab_size,
                              min_frequency=bpe.min_frequency, max_token_length=bpe.max_token_length)
    tok.save(path)
    n_codes = sum(len(s) for s in seqs)
    n_tokens = sum(len(tok.encode(s)) for s in seqs)
    return {"vocab_size": tok.vocab_size, "mean_token_length": n_codes / max(n_tokens, 1),
            "codes_used": len({c for s in seqs for c in s})}


def codebook_health(history: list[dict], num_codes: int) -> dict:
    """How the stage-I codebook fared over the epochs of a :func:`fit` history:

    * ``vq_loss`` / ``vq_vs_best``: the VQ terms (codebook + commitment, unweighted) at the end and over their best;
      they grow with the scale of the action vectors, so they are reported, not judged;
    * ``loss_regression``: how much of its progress the total loss has given back at the end, (end − best) /
      (first − best): 0 = at its best, 1 = back where it started (the diverging codebook of the gradient VQ: 1.5–2.2);
    * ``codes_used`` and ``perplexity`` at the end;
    * ``diverged``: the total loss gave back more than half its progress, or the codebook collapsed (perplexity
      below 1.5: about one code in use).

    Examples:
        >>> h = [{"loss": 5.0, "codebook": .1, "commitment": .1, "codes_used": 4, "code_perplexity": 3.0},
        ...      {"loss": -2.0, "codebook": .2, "commitment": .1, "codes_used": 4, "code_perplexity": 3.5},
        ...      {"loss": 4.0, "codebook": .3, "commitment": .2, "codes_used": 1, "code_perplexity": 1.0}]
        >>> out = codebook_health(h, 4)
        >>> round(out["loss_regression"], 3), out["diverged"]
        (0.857, True)
        >>> codebook_health(h[:2], 4)["diverged"]
        False
    """
    import math

    if not history:
        return {}
    losses = [float(h["loss"]) for h in history]
    vq = [float(h.get("codebook", 0.0)) + float(h.get("commitment", 0.0)) for h in history]
    first, best, end = losses[0], min(losses), losses[-1]
    regression = (end - best) / (first - best) if first > best else 0.0
    last = history[-1]
    codes, perp = float(last.get("codes_used", math.nan)), float(last.get("code_perplexity", math.nan))
    return {"vq_loss": vq[-1], "vq_vs_best": vq[-1] / min(vq) if min(vq) > 0 else math.nan,
            "loss_regression": regression, "codes_used": codes, "perplexity": perp,
            "quantization_error": float(last.get("quantization_error", math.nan)),
            "diverged": bool(regression > 0.5 or perp < 1.5)}


def main(cfg: PretrainPriseConfig) -> dict:
    """Stages I and II; returns the final metrics, the checkpoint and the tokenizer paths."""
    from torchrl_skills.modules.normalization import fit_input_normalization
    from torchrl_skills.modules.prise import make_prise_model
    from torchrl_skills.objectives.prise import PriseLoss

    start = time.time()
    run_dir = start_run(cfg)
    ds = open_demos(cfg.data)
    check_task_ids(ds, cfg.model.num_tasks, "model")
    log.info("pretrain-prise: %d episodes, %d steps", ds.num_episodes, ds.num_steps)
    model = make_prise_model(cfg.model).to(cfg.optim.device)
    fit_input_normalization(model, ds)  # the training demos' statistics, stored in every checkpoint
    loss = PriseLoss(model, **dataclasses.asdict(cfg.loss))
    loader = ds.episode_loader(cfg.data.batch_size, shuffle=True, seed=cfg.optim.seed)
    logger = make_logger(cfg.log.backend, run_dir, "pretrain-prise", project=cfg.log.project)

    seen: list[dict] = []
    warned = {"diverged": False}

    def stage_two(epoch: int, metrics: dict) -> dict:  # the codebook's health; the vocabulary of each checkpoint
        seen.append(metrics)
        health = codebook_health(seen, cfg.model.num_codes)
        if health["diverged"] and not warned["diverged"] and epoch > 5:
            warned["diverged"] = True
            why = (f"the total loss gave back {100 * health['loss_regression']:.0f} % of its progress"
                   if health["loss_regression"] > 0.5 else f"perplexity {health['perplexity']:.1f}: the codebook collapsed")
            log.warning("pretrain-prise epoch %d: the codebook is diverging (%s; %d of %d codes used, VQ loss %.1fx its "
                        "best); the EMA codebook (model.vq_ema_decay > 0, the default) keeps it stable", epoch, why,
                        health["codes_used"], cfg.model.num_codes, health["vq_vs_best"])
        out = {f"codebook_{k}": float(v) for k, v in health.items() if k in ("vq_vs_best", "loss_regression")}
        if epoch % cfg.optim.checkpoint_every and epoch != cfg.optim.epochs:
            return out
        return out | learn_vocabulary(model, ds, cfg.bpe, tokenizer_path(run_dir, epoch))

    out = fit_model(loss, model, loader, cfg.optim, run_dir, kind="prise", model_config=cfg.model, logger=logger,
                    on_epoch_end=stage_two, desc="pretrain-prise",
                    val_loader=validation_loader(cfg.data))
    final = tokenizer_path(run_dir, out["epoch"])
    vocab = {}
    if is_main():  # under torchrun rank 0 writes (stage II ran there, in fit's on_epoch_end)
        vocab = learn_vocabulary(model, ds, cfg.bpe, final) if not final.is_file() else {}
        (run_dir / "tokenizer.json").write_text(final.read_text())
    last = out["history"][-1] if out["history"] else {}
    health = codebook_health(out["history"], cfg.model.num_codes)
    if health:
        log.info("pretrain-prise codebook: %d of %d codes used, perplexity %.2f, quantisation error %.3f, the total loss "
                 "%.0f %% off its best%s", health["codes_used"], cfg.model.num_codes, health["perplexity"],
                 health["quantization_error"], 100 * health["loss_regression"],
                 " (DIVERGED)" if health["diverged"] else "")
    return {
        "epochs": out["epoch"],
        "resumed_from": out["resumed_from"],
        "checkpoint": str(out["ckpt"]),
        "tokenizer": str(run_dir / "tokenizer.json"),
        "codebook": health,
        "final": {k: v for k, v in (last | vocab).items() if isinstance(v, (int, float))},
        "wall_time_s": round(time.time() - start, 1),
    }
