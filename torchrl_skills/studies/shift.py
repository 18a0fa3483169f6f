"""One cell of the shift study: train ``num_seeds`` BC policies, keep the best by held-out MSE, evaluate them."""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

from tensordict import TensorDictBase
from torch import nn

from torchrl_skills.studies.bc import evaluate_policy, make_eval_policy, train_bc_policy
from torchrl_skills.studies.cells import Cell

__all__ = ["BCSettings", "StudyContext", "run_study_cell"]

@dataclass
class BCSettings:
    """BC hyperparameters shared by every cell (see :func:`train_bc_policy`)."""

    hidden: tuple = (256, 256, 256, 256)
    steps: int = 1000
    batch_size: int = 128
    finetune_steps: int | None = None  # None: ``steps`` (LP-FT's finetuning budget = its probe's)
    finetune_batch_size: int | None = None  # None: ``batch_size`` (the same batch in both phases)
    lr_probe: float = 1e-3
    lr_finetune: float = 1e-4
    num_checkpoints: int = 4


@dataclass
class StudyContext:
    """What every cell of one study needs: demos, validation steps, encoders, the target env and the settings.

    Attributes:
        demos: ``num_demos -> in-memory steps`` of the first ``num_demos`` downstream demos.
        val: held-out validation steps (the offline selection set).
        encoders: ``(magnitude, objective, encoder_seed) -> pretrained encoder``.
        make_random_encoder: ``seed -> randomly initialised encoder`` (the random-CNN and scratch references: init
            ``encoder_seed`` is the pretrained encoders' own initialisation of that seed).
        eval_env: the target env (reused by every cell), or a
            :class:`~torchrl_skills.evaluation.distributed.ShardedEvaluator` of it (several workers).
        bc: :class:`BCSettings`.
        num_seeds: BC seeds per cell (Paper B: 5).
        keep_seeds: seeds kept by held-out MSE (Paper B: 3).
        eval_episodes: rollouts per kept seed (Paper B: 50).
        max_steps: rollout step limit.
        seed: base seed (BC seed ``s`` of a cell is ``1000 * seed + s``; rollouts are seeded with ``eval_seed``).
        eval_seed: the rollouts' env seed (every policy sees the same episodes).
        eval_seeding: ``"per_episode"`` (rollout i from a seed of ``(eval_seed, i)``) or ``"chained"`` (the env
            seeded once; the studies before the sharded evaluation); see :func:`evaluate_policy`.
        deterministic: act with the Gaussian policy's mean (True) or sample it (False, Paper B's Gaussian policy).
    """

    demos: Callable[[int], TensorDictBase]
    val: TensorDictBase
    encoders: Mapping[tuple, nn.Module]
    make_random_encoder: Callable[[int], nn.Module]
    eval_env: Any
    bc: BCSettings
    num_seeds: int = 5
    keep_seeds: int = 3
    eval_episodes: int = 50
    max_steps: int = 100
    seed: int = 0
    eval_seed: int = 12345
    eval_seeding: str = "per_episode"
    deterministic: bool = True


def run_study_cell(cell: Cell, ctx: StudyContext) -> dict:
    """Train ``ctx.num_seeds`` BC policies for ``cell``, keep the ``ctx.keep_seeds`` lowest held-out MSEs, evaluate them.

    Returns:
        the cell's record: per-seed held-out MSE, the kept seeds and their success rates, ``success_mean`` ±
        ``success_se`` (standard error over kept seeds, ddof = 1; 0 with one seed) and the train / eval times.
    """
    from torchrl_skills.evaluation.selection import mean_stderr

    fixed = None
    if cell.objective == "state":
        mode = "state"
    elif cell.objective in ("random_cnn", "scratch_cnn"):
        if cell.encoder_seed is None:
            raise ValueError(f"cell {cell.cell_id}: the {cell.objective} reference needs an encoder_seed (its init)")
        mode = "frozen" if cell.objective == "random_cnn" else "finetune"
        fixed = ctx.make_random_encoder(cell.encoder_seed)
    else:
        mode = cell.mode
        key = (cell.magnitude, cell.objective, cell.encoder_seed)
        if key not in ctx.encoders:
            raise KeyError(f"cell {cell.cell_id}: no pretrained encoder for {key}; have {sorted(ctx.encoders)}")
        fixed = ctx.encoders[key]
    train = ctx.demos(cell.num_demos)
    t0 = time.perf_counter()
    results = []
    for s in range(ctx.num_seeds):
        seed = 1000 * ctx.seed + s
        results.append(train_bc_policy(mode, train, ctx.val, encoder=fixed, seed=seed, **asdict(ctx.bc)))
    train_s = time.perf_counter() - t0
    mse = [r["val_mse"] for r in results]
    kept = sorted(range(len(results)), key=lambda i: mse[i])[: ctx.keep_seeds]
    t1 = time.perf_counter()
    evals = [evaluate_policy(make_eval_policy(results[i]), ctx.eval_env, episodes=ctx.eval_episodes,
                             max_steps=ctx.max_steps, seed=ctx.eval_seed, seeding=ctx.eval_seeding,
                             deterministic=ctx.deterministic) for i in kept]
    eval_s = time.perf_counter() - t1
    successes = [e["success_rate"] for e in evals]
    mean, se = mean_stderr(successes)
    episodes = [s for e in evals for s in e["successes"]]
    p = sum(episodes) / len(episodes)
    return {
        "policy_mode": mode,
        "val_mse": mse,
        "best_steps": [r["best_step"] for r in results],
        "best_phases": [r["best_phase"] for r in results],
        "kept_best_phases": [results[i]["best_phase"] for i in kept],
        "probe_val_mse": [r["probe_val_mse"] for r in results],
        "val_curves": [r["val_curve"] for r in results],
        "train_loss": [r["train_loss"] for r in results],
        "kept_seeds": [results[i]["seed"] for i in kept],
        "kept_val_mse": [mse[i] for i in kept],
        "kept_successes": successes,
        "kept_mean_length": [e["mean_length"] for e in evals],
        "success_mean": mean,
        "success_se": 0.0 if math.isnan(se) else se,
        "episode_se": math.sqrt(p * (1 - p) / len(episodes)),
        "num_episodes": len(episodes),
        # episodes a fault ended (policy_error, sim_error, nan_action, nan_observation): counted as failures
        "faults": {k: sum(e.get("faults", {}).get(k, 0) for e in evals)
                   for k in sorted({k for e in evals for k in e.get("faults", {})})},
        "num_train_steps": int(train.batch_size[0]),
        "train_s": train_s,
        "eval_s": eval_s,
    }
