"""Is the skill model using its skills? The mechanism checks of Paper A's §3.5, measured on demos.

A working parameterized-skill model has (i) a posterior q(k_t | τ) well below log K in entropy (it commits to a
skill), (ii) a subpolicy π^A whose action likelihood gets clearly worse when the skill parameter z is zeroed or
swapped for another skill's (z carries what π^A needs), and (iii) a prior π^K that agrees with q (the skill can be
chosen at run time). Degenerate mode (ii) of §3.5 — π^A acting without z — shows up as a near-uniform q and a
ΔNLL of about 0. :func:`skill_mechanism` measures all three on padded demo batches.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.5.
"""
from __future__ import annotations

import math
from typing import Iterable

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from torchrl_skills import keys
from torchrl_skills.evaluation.acting import valid_mask
from torchrl_skills.modules.heads import GMMGripperDistribution

__all__ = ["skill_mechanism"]


def _skill_nll(model, td: TensorDictBase, z: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Per-step − Σ_k w(k) log π^A(a_t | s_t, z(k)) for z ``[B, T, K, Z]``."""
    pia = model.pi_a
    td = td.copy()
    td.set(pia.tensor_keys.param, z)
    if pia.net.skill_embed is not None:
        B, T, K = weights.shape
        td.set(pia.tensor_keys.index, torch.arange(K).expand(B, T, K))
    pia(td)
    dist = GMMGripperDistribution(**{name: td.get(key) for name, key in pia.dist_keys().items()})
    action = td.get(keys.ACTION).to(z.dtype)
    return -(weights * dist.log_prob(action.unsqueeze(-2))).sum(-1)


@torch.no_grad()
def skill_mechanism(model, batches: Iterable[TensorDictBase], *, seed: int = 0) -> dict:
    """Posterior entropy, z-ablations of π^A's NLL and prior agreement of a skill model over demo batches.

    Every quantity is a mean over the valid steps of all batches. The NLL is q-weighted (exact marginal over k)
    with q's mean z; ``nll_zero_z`` sets every z to 0; ``nll_swap_skill`` gives each skill the z of the next skill
    (k → k + 1 mod K) of the same episode; ``nll_swap_episode`` gives each episode the z of another episode of the
    batch (a random derangement). ``delta_*`` is the ablated NLL minus the NLL, in nats per step.

    Args:
        model: a :class:`~torchrl_skills.modules.skills.SkillModel`.
        batches: padded ``[B, T]`` demo batches (``DemoDataset.episode_loader``), with ``keys.MASK``.

    Keyword Args:
        seed (int): seed of the episode derangement.

    Returns:
        dict of floats: ``posterior_entropy``, ``log_k``, ``entropy_ratio`` (entropy / log K), ``nll``,
        ``nll_zero_z``, ``nll_swap_skill``, ``nll_swap_episode``, ``delta_zero_z``, ``delta_swap_skill``,
        ``delta_swap_episode``, ``prior_agreement`` (argmax π^K = argmax q), ``steps``.

    Examples:
        >>> from torchrl_skills.modules.skills import make_skill_model
        >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> out = skill_mechanism(model, [tiny_skill_batch(3, 5, config=model.config)])
        >>> sorted(out)[:4], out["steps"]
        (['delta_swap_episode', 'delta_swap_skill', 'delta_zero_z', 'entropy_ratio'], 13)
    """
    from torchrl.modules import set_recurrent_mode

    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    steps = 0
    K = model.config.num_skills
    try:
        for batch in batches:
            td = batch.copy()
            B, T = td.batch_size
            mask = valid_mask(td)
            with set_recurrent_mode(True):
                model.encoder(td)
                model.q(td)
                model.pi_k(td)
            q_logp = F.log_softmax(td.get(model.q.tensor_keys.logits), -1)
            w = q_logp.exp()
            z = td.get(model.q.tensor_keys.loc)  # [B, T, K, Z]
            with set_recurrent_mode(True):
                nll = _skill_nll(model, td, z, w)
                zero = _skill_nll(model, td, torch.zeros_like(z), w)
                swap_k = _skill_nll(model, td, z.roll(1, dims=-2), w)
                if B > 1:
                    perm = torch.randperm(B, generator=g)
                    while bool((perm == torch.arange(B)).any()):
                        perm = torch.randperm(B, generator=g)
                    # another episode's z for the same skill, at the matching step (clamped to its length)
                    lengths = mask.sum(-1)
                    t_idx = torch.minimum(torch.arange(T).expand(B, T), (lengths[perm] - 1).clamp_min(0).unsqueeze(-1))
                    z_other = z[perm.unsqueeze(-1), t_idx]
                    swap_e = _skill_nll(model, td, z_other, w)
                else:
                    swap_e = torch.full_like(nll, float("nan"))
            ent = -(w * q_logp).sum(-1)
            agree = (td.get(model.pi_k.tensor_keys.logits).argmax(-1) == q_logp.argmax(-1)).to(nll.dtype)
            for name, value in (("posterior_entropy", ent), ("nll", nll), ("nll_zero_z", zero),
                                ("nll_swap_skill", swap_k), ("nll_swap_episode", swap_e), ("prior_agreement", agree)):
                sums[name] = sums.get(name, 0.0) + float(value[mask].sum())
            steps += int(mask.sum())
    finally:
        model.train(was_training)
    if steps == 0:
        raise ValueError("skill_mechanism: the batches hold no valid step.")
    out = {name: total / steps for name, total in sums.items()}
    out["log_k"] = math.log(K)
    out["entropy_ratio"] = out["posterior_entropy"] / out["log_k"]
    for name in ("zero_z", "swap_skill", "swap_episode"):
        out[f"delta_{name}"] = out[f"nll_{name}"] - out["nll"]
    out["steps"] = steps
    return out
