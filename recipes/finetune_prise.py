"""PRISE stage III on one held-out task: train the token policy (and the decoder), evaluate closed loop each epoch.

``torchrl-skills finetune-prise --preset cpu pretrained=runs/prise/pretrain data.tasks=[robosuite/Lift]``

Loads a pretrain-prise checkpoint (a file, or a run directory: its latest checkpoint or ``pretrained_epoch``) and
the BPE tokenizer learnt from that checkpoint's codes, adds a token policy over the vocabulary and trains it with
:class:`~torchrl_skills.objectives.prise.PriseTokenLoss`: at step t the label is the longest vocabulary token that
starts the code sequence from t on; the encoder, the history transformer and the codebook stay frozen, the decoder
is finetuned unless ``loss.finetune_decoder=false``. After every ``eval.every`` epochs the PRISE actor
(encoder → transformer → token → code buffer → decoder, one code per step) runs ``eval.num_rollouts`` closed-loop
episodes. Results go to ``<run_dir>/results.csv`` (one row per evaluated epoch, Table-1 layout) and
``success_curve.png``; the field names of the config are FinetuneSkillsConfig's.

Reference:
    Zheng et al., "PRISE: LLM-Style Sequence Compression for Learning Temporal Action Abstractions in Control",
    ICML 2024, §4.3 (downstream adaptation).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from torchrl_skills.recipes.pretrain_prise import tokenizer_path
from torchrl_skills.utils import make_logger, seed_everything
from torchrl_skills.utils.distributed import is_main
from torchrl_skills.training import (
    DataConfig, EvalConfig, FinetuneRunConfig, LogConfig, OptimConfig, check_task_ids, evaluation_hook, fit_model,
    load_model_checkpoint, model_config_from, open_demos, results_from_history, start_run, validation_loader,
)

log = logging.getLogger(__name__)


@dataclass
class TokenLossConfig:
    """Stage III loss (defaults: PRISE)."""

    finetune_decoder: bool = True
    """Also finetune the action decoder on the task's demos (PRISE: true)."""
    decoder_weight: float = 1.0
    """α, the weight of the decoder NLL (PRISE: 1)."""
    label: str = "longest_prefix"
    """Token label at t: "longest_prefix" (longest vocabulary token starting the codes from t) or "bpe" (the first
    token of the BPE encoding of the codes from t on, as PRISE's code)."""

    def __post_init__(self):
        if self.label not in ("longest_prefix", "bpe"):
            raise ValueError(f"loss.label must be 'longest_prefix' or 'bpe', got {self.label!r}")
        if self.decoder_weight < 0:
            raise ValueError(f"loss.decoder_weight must be >= 0, got {self.decoder_weight}")


@dataclass
class FinetunePriseConfig(FinetuneRunConfig):
    """finetune-prise: a pretrained PRISE run + one held-out task in, success per epoch out (the shared fields:
    :class:`~torchrl_skills.training.FinetuneRunConfig`; ``pretrained`` is a pretrain-prise checkpoint file or
    run directory, whose tokenizers/ must be next to checkpoints/)."""

    _job: ClassVar[str] = "finetune-prise"

    pretrained: str = "runs/prise/pretrain"
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5))
    """Epochs, lr (PRISE: 1e-4), seed."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/prise/finetune"))
    method: str = "prise"
    loss: TokenLossConfig = field(default_factory=TokenLossConfig)
    """Token-policy loss."""


def smoke() -> FinetunePriseConfig:
    """Seconds: 2 epochs, 2 short rollouts in a state-only Lift."""
    return FinetunePriseConfig(
        pretrained="runs/smoke/pretrain-prise", data=DataConfig(root="runs/smoke/demos", tasks=["robosuite/Lift"], batch_size=2),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1),
        eval=EvalConfig(task="robosuite/Lift", dataset_task="robosuite/Lift", num_rollouts=2, max_steps=10, cameras=[],
                        object_state_dim=23, every=2),
        log=LogConfig(run_dir="runs/smoke/finetune-prise", backend="none"),
    )


def cpu() -> FinetunePriseConfig:
    """Minutes on a 2-core CPU (the skills-pipeline cpu settings): Lift held out, state features, 100 epochs of
    batch 2 at lr 1e-3, 6 rollouts of <= 100 steps every 50 epochs."""
    return FinetunePriseConfig(
        pretrained="runs/prise/pretrain",
        data=DataConfig(root="runs/skills/demos", tasks=["robosuite/Lift"], batch_size=2),
        optim=OptimConfig(epochs=100, lr=1e-3, checkpoint_every=50, grad_clip=1.0, num_threads=1),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=6, max_steps=100, cameras=[], object_state_dim=23, every=50),
        log=LogConfig(run_dir="runs/prise/finetune"),
    )


def paper() -> FinetunePriseConfig:
    """Paper A's protocol: 20 epochs, batch 2, 50 demos, 20 rollouts of <= 600 steps after every epoch, two 128-px
    cameras; PRISE's lr 1e-4."""
    return FinetunePriseConfig(
        data=DataConfig(root="runs/skills/demos", tasks=["robosuite/Lift"], batch_size=2, num_demos=50),
        optim=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=20, max_steps=600, image_size=128, every=1),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def load_prise_model(path, epoch: int = 0, device="cpu"):
    """Rebuild the PRISE model of a checkpoint and load its tokenizer; returns (model, payload, tokenizer).

    For a pretrain-prise checkpoint the tokenizer is ``<run_dir>/tokenizers/tokenizer_<epoch>.json`` of the
    checkpoint's epoch. A finetune-prise checkpoint already holds its token policy and token table; its tokenizer
    is the ``<run_dir>/tokenizer.json`` that finetune-prise copies (None if absent).

    Raises:
        FileNotFoundError: no checkpoint, or no tokenizer for a pretrain-prise checkpoint's epoch.
    """
    from torchrl_skills.modules.prise import CodeTokenizer, PriseModelConfig, make_prise_model

    model, payload = load_model_checkpoint(path, "prise", lambda c: make_prise_model(model_config_from(PriseModelConfig, c)), epoch=epoch,
                                           device=device, recipe="pretrain-prise")
    run_dir = Path(payload["path"]).parent.parent
    if model.token_policy is not None:
        tok_file = run_dir / "tokenizer.json"
        return model, payload, CodeTokenizer.load(tok_file) if tok_file.is_file() else None
    tok_file = tokenizer_path(run_dir, int(payload.get("epoch", 0)))
    if not tok_file.is_file():
        raise FileNotFoundError(f"no PRISE tokenizer for {payload['path']} (expected {tok_file}); re-run pretrain-prise "
                                f"on {run_dir} to write it")
    return model, payload, CodeTokenizer.load(tok_file)


def main(cfg: FinetunePriseConfig) -> dict:
    """Finetune + evaluate; returns success per evaluated epoch, its mean, and ``results_csv``."""
    from torchrl_skills.evaluation.plots import plot_success_curve
    from torchrl_skills.modules.prise import PRISE_REFILL, codes_per_token, make_prise_actor
    from torchrl_skills.objectives.prise import PriseTokenLoss

    start = time.time()
    run_dir = start_run(cfg)
    model, payload, tokenizer = load_prise_model(cfg.pretrained, cfg.pretrained_epoch, cfg.optim.device)
    seed_everything(cfg.optim.seed)  # the token-policy init and data order do not depend on what loading consumed
    if model.token_policy is None:
        model.add_token_policy(tokenizer)
    if tokenizer is not None and is_main():
        tokenizer.save(run_dir / "tokenizer.json")  # so that load_prise_model reads this run's checkpoints too
    ds = open_demos(cfg.data)
    check_task_ids(ds, model.config.num_tasks, "the pretrained model's config")
    task_name = cfg.eval.dataset_task or cfg.data.tasks[0]
    task_id = ds.task_id(task_name)
    loss = PriseTokenLoss(model, tokenizer=tokenizer, **dataclasses.asdict(cfg.loss))
    loader = ds.episode_loader(cfg.data.batch_size, shuffle=True, seed=cfg.optim.seed)
    logger = make_logger(cfg.log.backend, run_dir, f"finetune-prise-{task_name}", project=cfg.log.project)
    refills: list = []

    def make_actor():
        return make_prise_actor(model, deterministic=cfg.eval.deterministic)

    hook, close = evaluation_hook(cfg.eval, make_actor, epochs=cfg.optim.epochs, task_id=task_id,
                                  record_key=PRISE_REFILL, records=refills)
    try:
        out = fit_model(loss, model, loader, cfg.optim, run_dir, kind="prise", model_config=model.config, logger=logger,
                        on_epoch_end=hook, desc=f"finetune-prise {task_name}",
                        val_loader=validation_loader(cfg.data))
    finally:
        close()
    pt = int(payload.get("epoch", -1))
    table = results_from_history(out["history"], method=cfg.method, task=task_name, seed=cfg.optim.seed, pretrain_epochs=pt)
    if is_main():  # under torchrun rank 0 writes
        table.to_csv(run_dir / "results.csv")
    if len(table) and is_main():
        plot_success_curve(table, run_dir / "success_curve.png", title=f"{cfg.method} on {task_name}")
    success = {r.epoch: r.success for r in table.records}
    last = out["history"][-1] if out["history"] else {}
    return {
        "method": cfg.method,
        "task": task_name,
        "seed": cfg.optim.seed,
        "pretrained": payload.get("path"),
        "pretrain_epochs": pt,
        "vocab_size": model.config.vocab_size,
        "success_by_epoch": success,
        "mean_success": sum(success.values()) / len(success) if success else float("nan"),
        "final_success": success[max(success)] if success else float("nan"),
        "train": {k: v for k, v in last.items() if isinstance(v, (int, float))},
        "rollout_codes_per_token": codes_per_token(refills),
        "results_csv": str(Path(cfg.log.run_dir) / "results.csv"),
        "wall_time_s": round(time.time() - start, 1),
    }
