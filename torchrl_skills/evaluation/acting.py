"""Can the policy act? Teacher-forced action scores and π^A's use of the state, measured on demos.

The mechanism checks (:mod:`~torchrl_skills.evaluation.mechanism`) score q and z. They were all healthy on a skill
model that succeeded 0/10 in closed loop on its own pretraining task, where BC succeeded 7/10: π^A's compressed
state had saturated, so its action was constant within a skill. These checks look at acting itself:

* :func:`skill_acting_diagnostics` — on demo batches, teacher-forced:
  - **q path**: π^A with q's argmax skill and that skill's posterior mean z (what pretraining fits);
  - **prior path**: π^A with π^K's argmax skill and π^Z's mean z of that skill at every step, from the demo's
    observations (what the acting chain does step by step, run in sequence mode);
  - for each: the mean squared error of the mode action's arm dims against the demo's (``*_arm_mse``) and the
    fraction of steps whose gripper command has the demo's sign (``*_gripper_agreement``);
  - **π^A's use of the state** (Markov π^A): the fraction of compressed-state entries with |c| > ``saturation``
    (``c_saturated``), c's pooled std within q's segments (``c_segment_std``), and the pooled std within q's segments
    of π^A's mode arm action (``action_segment_std``) against the demos' own (``demo_action_segment_std``). A π^A
    whose c is constant within a segment acts open loop within the skill: its action std is 0 while the demos'
    is not.
* :func:`bc_acting_diagnostics` — the same teacher-forced scores for a BC actor (the reference).
* :func:`state_use_checks` — pass / fail of π^A's use of the state from those figures.

Closed-loop success on the pretraining tasks is measured by
:func:`~torchrl_skills.training.closed_loop_success` (it builds the envs).

"Pooled std within segments" is ``sqrt(Σ_segments Σ_t (x_t − x̄_segment)² / Σ_segments n_segment)`` over every
maximal run of one q skill in every episode, averaged over the dims.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.5 (the compressed
    subpolicy), §4 (closed-loop success).
"""
from __future__ import annotations

import logging
import math
from typing import Iterable

import torch
from tensordict import TensorDictBase

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution

__all__ = ["segment_pooled_std", "skill_acting_diagnostics", "bc_acting_diagnostics", "state_use_checks"]

log = logging.getLogger(__name__)


def valid_mask(td: TensorDictBase) -> torch.Tensor:
    """The ``[B, T]`` bool mask of a batch of padded episodes (``keys.MASK``; all valid when absent)."""
    B, T = td.batch_size
    mask = td.get(keys.MASK, None)
    return torch.ones(B, T, dtype=torch.bool) if mask is None else mask.reshape(B, T).bool()


def _segment_sums(x: torch.Tensor, seg: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """(Σ squared deviations from each segment's mean, Σ segment lengths) over the valid steps, summed over dims /
    averaged over dims. ``x [B, T, D]``, ``seg [B, T]`` (a label whose runs are the segments), ``mask [B, T]``."""
    B, T, D = x.shape
    x = x.double()
    # a new segment starts at t = 0 and wherever the label changes; padded steps get their own ids (masked out)
    start = torch.ones(B, T, dtype=torch.bool, device=x.device)
    start[:, 1:] = seg[:, 1:] != seg[:, :-1]
    ids = torch.cumsum(start.reshape(-1).long(), 0) - 1  # a global segment id per (b, t)
    m = mask.reshape(-1).bool()
    ids, xf = ids[m], x.reshape(-1, D)[m]
    if ids.numel() == 0:
        return 0.0, 0.0
    n_seg = int(ids.max()) + 1
    count = torch.zeros(n_seg, dtype=x.dtype, device=x.device).index_add_(0, ids, torch.ones_like(ids, dtype=x.dtype))
    total = torch.zeros(n_seg, D, dtype=x.dtype, device=x.device).index_add_(0, ids, xf)
    mean = total / count.clamp_min(1).unsqueeze(-1)
    ss = ((xf - mean[ids]) ** 2).sum(0)  # [D]
    return float(ss.mean()), float(count.sum())


def segment_pooled_std(x: torch.Tensor, seg: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Pooled std of ``x [B, T, D]`` within the runs of constant ``seg [B, T]`` (per episode), averaged over dims.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[[0.], [2.], [5.], [5.]]])
        >>> seg = torch.tensor([[0, 0, 1, 1]])
        >>> segment_pooled_std(x, seg)  # deviations ±1, ±1, 0, 0 over 4 steps
        0.7071067811865476
    """
    mask = torch.ones(seg.shape, dtype=torch.bool, device=seg.device) if mask is None else mask
    ss, n = _segment_sums(x, seg, mask)
    return math.sqrt(ss / n) if n else math.nan


class _Sums:
    """Running sums of per-step scores over batches (means over valid steps at the end)."""

    def __init__(self):
        self.values: dict[str, float] = {}
        self.counts: dict[str, float] = {}

    def add(self, name: str, total: float, count: float) -> None:
        self.values[name] = self.values.get(name, 0.0) + float(total)
        self.counts[name] = self.counts.get(name, 0.0) + float(count)

    def mean(self, name: str) -> float:
        c = self.counts.get(name, 0.0)
        return self.values[name] / c if c else math.nan

    def pooled_std(self, name: str) -> float:
        return math.sqrt(self.mean(name)) if self.counts.get(name) else math.nan


def _action_scores(sums: _Sums, prefix: str, mode: torch.Tensor, action: torch.Tensor, mask: torch.Tensor,
                   arm_dim: int, gripper: bool) -> None:
    m = mask.bool()
    n = float(m.sum())
    err = ((mode[..., :arm_dim] - action[..., :arm_dim].to(mode.dtype)) ** 2).mean(-1)
    sums.add(f"{prefix}_arm_mse", float(err[m].sum()), n)
    if gripper:
        agree = ((mode[..., arm_dim] > 0) == (action[..., arm_dim] > 0)).to(torch.float64)
        sums.add(f"{prefix}_gripper_agreement", float(agree[m].sum()), n)


def _gather_k(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``x [B, T, K, Z]`` at skill ``k [B, T]`` → ``[B, T, Z]``."""
    return x.gather(-2, k[..., None, None].expand(*k.shape, 1, x.shape[-1])).squeeze(-2)


def _subpolicy_mode(model, td: TensorDictBase, z: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    pia = model.pi_a
    td = td.copy()
    td.set(pia.tensor_keys.param, z)
    if pia.net.skill_embed is not None:
        td.set(pia.tensor_keys.index, k)
    pia(td)
    return GMMGripperDistribution(**{name: td.get(key) for name, key in pia.dist_keys().items()}).deterministic_sample


@torch.no_grad()
def skill_acting_diagnostics(model, batches: Iterable[TensorDictBase], *, saturation: float = 0.99) -> dict:
    """Teacher-forced action scores of the q path and the prior path, and π^A's use of the state (see the module
    docstring), over the valid steps of padded ``[B, T]`` demo batches (``DemoDataset.episode_loader``).

    Args:
        model: a :class:`~torchrl_skills.modules.skills.SkillModel`.
        batches: padded demo batches with ``keys.MASK``.

    Keyword Args:
        saturation (float): |c| above this counts as saturated.

    Returns:
        dict of floats: ``q_arm_mse``, ``q_gripper_agreement``, ``prior_arm_mse``, ``prior_gripper_agreement``,
        ``prior_skill_agreement`` (argmax π^K = argmax q), ``c_saturated``, ``c_segment_std`` (NaN for the LSTM π^A),
        ``action_segment_std``, ``prior_action_segment_std`` (π^A's mode action on the prior path, within q's
        segments), ``demo_action_segment_std``, ``gripper_open_fraction`` (the demos' open-gripper steps: the
        agreement of an always-open gripper), ``q_segment_length`` (mean steps per q segment), ``steps``.

    Examples:
        >>> from torchrl_skills.modules.skills import make_skill_model
        >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> out = skill_acting_diagnostics(model, [tiny_skill_batch(3, 5, config=model.config)])
        >>> out["steps"], 0 <= out["c_saturated"] <= 1
        (13, True)
    """
    from torchrl.modules import set_recurrent_mode

    was_training = model.training
    model.eval()
    cfg = model.config
    arm, grip = cfg.arm_dim, cfg.gripper
    sums = _Sums()
    markov = model.pi_a.net.variant == "markov"
    try:
        for batch in batches:
            td = batch.copy()
            B, T = td.batch_size
            mask = valid_mask(td)
            n = float(mask.sum())
            with set_recurrent_mode(True):
                model.encoder(td)
                model.q(td)
                model.pi_k(td)
                model.pi_z(td)
                qk, pk, pz = model.q.tensor_keys, model.pi_k.tensor_keys, model.pi_z.tensor_keys
                k_q = td.get(qk.logits).argmax(-1)
                z_q = _gather_k(td.get(qk.loc), k_q)
                k_p = td.get(pk.logits).argmax(-1)
                z_p = _gather_k(td.get(pz.loc), k_p)
                a_q = _subpolicy_mode(model, td, z_q, k_q)
                a_p = _subpolicy_mode(model, td, z_p, k_p)
            action = td.get(keys.ACTION)
            _action_scores(sums, "q", a_q, action, mask, arm, grip)
            _action_scores(sums, "prior", a_p, action, mask, arm, grip)
            sums.add("prior_skill_agreement", float((k_p == k_q)[mask].sum()), n)
            if grip:
                sums.add("gripper_open_fraction", float((action[..., arm] <= 0)[mask].sum()), n)
            for name, x in (("action_segment_std", a_q[..., :arm]), ("prior_action_segment_std", a_p[..., :arm]),
                            ("demo_action_segment_std", action[..., :arm].to(a_q.dtype))):
                sums.add(name, *_segment_sums(x, k_q, mask))
            if markov:
                c = model.pi_a.net.compress(td.get(model.pi_a.tensor_keys.state).to(z_q.dtype), z_q)
                sat = (c.abs() > saturation).to(torch.float64).mean(-1)
                sums.add("c_saturated", float(sat[mask].sum()), n)
                sums.add("c_segment_std", *_segment_sums(c, k_q, mask))
            start = torch.ones(B, T, dtype=torch.bool)
            start[:, 1:] = k_q[:, 1:] != k_q[:, :-1]
            sums.add("q_segment_length", n, float((start & mask).sum()))
            sums.add("steps", n, 1.0)
    finally:
        model.train(was_training)
    out = {name: sums.mean(name) for name in ("q_arm_mse", "q_gripper_agreement", "prior_arm_mse",
                                              "prior_gripper_agreement", "prior_skill_agreement", "c_saturated",
                                              "gripper_open_fraction", "q_segment_length")}
    for name in ("c_segment_std", "action_segment_std", "prior_action_segment_std", "demo_action_segment_std"):
        out[name] = sums.pooled_std(name)
    out["steps"] = int(sums.values.get("steps", 0))
    return out


@torch.no_grad()
def bc_acting_diagnostics(actor, batches: Iterable[TensorDictBase], *, arm_dim: int = 6, gripper: bool = True) -> dict:
    """Teacher-forced action scores of a BC actor (:func:`~torchrl_skills.modules.bc.make_bc_model`): ``arm_mse``,
    ``gripper_agreement`` and ``action_segment_std`` is not defined (no skills); ``steps``."""
    from torchrl.modules import set_recurrent_mode

    was_training = actor.training
    actor.eval()
    sums = _Sums()
    try:
        for batch in batches:
            td = batch.copy()
            B, T = td.batch_size
            mask = valid_mask(td)
            with set_recurrent_mode(True):
                mode = actor.get_dist(td).deterministic_sample
            _action_scores(sums, "bc", mode, td.get(keys.ACTION), mask, arm_dim, gripper)
            sums.add("steps", float(mask.sum()), 1.0)
    finally:
        actor.train(was_training)
    out = {"arm_mse": sums.mean("bc_arm_mse"), "steps": int(sums.values.get("steps", 0))}
    if gripper:
        out["gripper_agreement"] = sums.mean("bc_gripper_agreement")
    return out


def state_use_checks(diag: dict, *, max_saturated: float = 0.5, min_spread: float = 0.25) -> dict:
    """Pass / fail of π^A's use of the state from :func:`skill_acting_diagnostics`:

    * ``"c not saturated"``: at most ``max_saturated`` of the compressed-state entries have |c| > 0.99 (skipped,
      i.e. True, for the LSTM π^A);
    * ``"action varies within skills"``: π^A's mode arm action varies within q's segments by at least
      ``min_spread`` times the demos' own within-segment spread. A state-blind π^A (a constant c, or a saturated
      one) acts open loop within a skill and fails it.

    Examples:
        >>> state_use_checks({"c_saturated": 1.0, "action_segment_std": 0.0, "demo_action_segment_std": 0.19})
        {'c not saturated': False, 'action varies within skills': False}
    """
    sat = diag.get("c_saturated", math.nan)
    return {
        "c not saturated": bool(math.isnan(sat) or sat <= max_saturated),
        "action varies within skills": bool(diag["action_segment_std"] >= min_spread * diag["demo_action_segment_std"]),
    }
