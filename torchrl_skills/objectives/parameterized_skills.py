"""The temporal-variational ELBO of "Learning Parameterized Skills from Demonstrations" (Eq. 4).

Per valid step t of a padded ``[B, T]`` demo batch (the mask comes from ``keys.MASK``):

* ``loss_nll``  = − Σ_k w_t(k) · log π^A(a_t | s_t, k, z_t(k)), with z_t(k) = loc + scale · ε drawn from q by
  reparameterisation (one ε per (episode, skill, parameter set); q's std is 1/100 by default, the reference
  code's N(0, 1)/100) and w_t = q(k_t) (exact marginal over k; ``skill_sampling="gumbel"`` uses a
  straight-through Gumbel-softmax sample instead). ``detached_nll_weight`` > 0 adds that weight times the same
  NLL with sg[w_t] (the reference code's "corrected" term, whose residual network it does not use);
* ``loss_kl_k`` = ``kl_k_weight`` · KL(q(k_t) ‖ π^K(k_t)) (exact, categorical);
* ``loss_kl_z`` = ``kl_z_weight`` · the z term: the reference code's ``z_term="mse"`` (default; the Gaussian KL
  with constant variances): Σ_k sg[q(k_t)] · mean_d (π^Z_loc(t, k) − z̄(k))², or Eq. 4's ``z_term="kl"``:
  Σ_k q(k_t) · KL(q(z | k) ‖ π^Z(z_t | k));
* ``loss_norm`` = ``norm_weight`` · ‖z̄(k*_t)‖² with k*_t = argmax q(k_t) (``norm_on="argmax"``, DEPS) or
  Σ_k q(k_t) ‖z̄(k)‖² (``norm_on="expected"``) — the skill-parameter norm penalty of §3.5;
* ``loss_switch`` (only with ``switch_weight`` > 0; not in the paper) = ``switch_weight`` · the probability that
  q switches skill between consecutive valid steps, 1 − Σ_k q(k_t) q(k_{t−1}): a skill-duration prior that
  favours longer segments.

z̄ is q's mean z (``z_stat="mean"``, the reference code) or the sampled z (``z_stat="sample"``). Every term is a
masked mean over the valid steps (the reference code divides each sum by the total valid length).
With ``finetune=True`` (§3.4) k and z come from π^K / π^Z instead of q: w_t = π^K(k_t) and z_t(k) = π^Z's mean
(``finetune_z="mean"``, the reference code) or a sample of π^Z (``finetune_z="sample"``); q is evaluated
without gradient, and only where a KL weight is non-zero (DEPS sets both to 0 and has no norm penalty when
finetuning: see :func:`~torchrl_skills.adaptation.make_skill_finetune_loss`).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Eq. 4, §3.4–3.5, App. C.1.
"""
from __future__ import annotations

import contextlib
import dataclasses

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution

__all__ = ["ParameterizedSkillLoss", "skill_diagnostics"]


def _masked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return torch.where(mask, x, torch.zeros_like(x))


def _standard_noise(noise: torch.Tensor | None, shape: tuple, like: torch.Tensor, stage: str) -> torch.Tensor:
    """The given reparameterisation noise after a shape check, or fresh N(0, 1) noise of ``shape`` like ``like``."""
    if noise is None:
        noise = torch.randn(*shape, device=like.device, dtype=like.dtype)
    if noise.shape != shape:
        raise ValueError(
            f"ParameterizedSkillLoss: noise must have shape {shape} in {stage}, got "
            f"{tuple(noise.shape)}."
        )
    return noise


def skill_diagnostics(
    skill: torch.Tensor,
    z_used: torch.Tensor,
    mask: torch.Tensor,
    num_skills: int,
    *,
    switch_threshold: float = 2.0,
    constant_threshold: float = 0.95,
) -> dict:
    """Detached segmentation statistics of a ``[B, T]`` skill sequence (argmax k) and its ``[B, T, Z]`` z.

    Returns ``skill_usage`` ([K] fraction of valid steps per skill), ``skill_usage_entropy`` (nats),
    ``skills_used`` (skills with > 1 % of steps), ``segment_length`` (valid steps per run of one skill, pooled over
    episodes), ``z_step_std`` (std of the used z over the valid steps of an episode, averaged),
    ``degenerate_switching`` (1.0 if segment_length < switch_threshold: a new skill at almost every step) and
    ``degenerate_constant`` (1.0 if one skill covers more than constant_threshold of the steps).

    Examples:
        >>> import torch
        >>> d = skill_diagnostics(torch.tensor([[0, 0, 1, 1]]), torch.zeros(1, 4, 2), torch.ones(1, 4, dtype=torch.bool), 3)
        >>> d["segment_length"].item(), d["skill_usage"].shape
        (2.0, torch.Size([3]))
    """
    with torch.no_grad():
        mask = mask.bool()
        n_valid = mask.sum().clamp_min(1).to(torch.float32)
        onehot = F.one_hot(skill.long(), num_skills).to(torch.float32) * mask.unsqueeze(-1)
        usage = onehot.sum((0, 1)) / n_valid
        entropy = -(usage * usage.clamp_min(1e-12).log()).sum()
        changed = (skill[:, 1:] != skill[:, :-1]) & mask[:, 1:] & mask[:, :-1]
        lengths = mask.sum(-1).to(torch.float32)
        segments = changed.sum(-1).to(torch.float32) + 1.0
        has = lengths > 0
        # pooled over episodes (total valid steps / total segments), as evaluation.segment_statistics
        seg_len = lengths[has].sum() / segments[has].sum() if has.any() else torch.zeros(())
        m = mask.unsqueeze(-1).to(z_used.dtype)
        cnt = m.sum(1).clamp_min(1.0)
        mean = (z_used * m).sum(1) / cnt
        var = (((z_used - mean.unsqueeze(1)) ** 2) * m).sum(1) / cnt
        z_std = var.clamp_min(0).sqrt().mean(-1)[has].mean() if has.any() else torch.zeros(())
        return {
            "skill_usage": usage,
            "skill_usage_entropy": entropy,
            "skills_used": (usage > 0.01).sum().to(torch.float32),
            "segment_length": seg_len,
            "z_step_std": z_std,
            "degenerate_switching": (seg_len < switch_threshold).to(torch.float32),
            "degenerate_constant": (usage.max() > constant_threshold).to(torch.float32),
        }


class ParameterizedSkillLoss(LossModule):
    """ELBO of Eq. 4 (pretraining) and the §3.4 finetuning objective for a :class:`~torchrl_skills.modules.SkillModel`.

    Args:
        encoder (TensorDictModuleBase): writes the per-step feature (``ObservationEncoder``).
        variational (TensorDictModuleBase): q (``VariationalModule``).
        discrete_policy (TensorDictModuleBase): π^K (``DiscreteSkillModule``).
        continuous_policy (TensorDictModuleBase): π^Z (``ContinuousSkillModule``).
        subpolicy (TensorDictModuleBase): π^A (``SubpolicyModule``).

    Keyword Args:
        kl_k_weight (float): weight of KL(q(k) ‖ π^K) (paper: 0.1).
        kl_z_weight (float): weight of the z term (paper: 0.01).
        norm_weight (float): weight of the skill-parameter norm penalty (paper: 0.1).
        z_term (str): ``"kl"`` (Gaussian KL weighted by q(k), Eq. 4) or ``"mse"`` (DEPS).
        norm_on (str): ``"argmax"`` (z of argmax-q skill, DEPS) or ``"expected"`` (q-weighted).
        skill_sampling (str): ``"marginal"`` (exact Σ_k q(k)·log π^A) or ``"gumbel"`` (straight-through sample).
        gumbel_tau (float): Gumbel-softmax temperature.
        z_noise_std (float): std of extra Gaussian noise on z in training mode, on top of q's own std (0; DEPS's
            1/100 noise is q's fixed std).
        z_stat (str): which z the z term and the norm penalty read: ``"mean"`` (q's mean, DEPS) or ``"sample"``.
        detached_nll_weight (float): weight of the extra NLL with detached skill weights (DEPS: 1; default 0).
        finetune (bool): sample (k, z) from π^K/π^Z instead of q; q gets no gradient.
        finetune_z (str): z while finetuning: ``"mean"`` (π^Z's mean, DEPS) or ``"sample"`` (π^Z sample).
        switch_weight (float): weight of the skill-duration prior ``loss_switch`` (0 = none, the paper).
        switch_threshold (float), constant_threshold (float): thresholds of the degenerate-mode flags.

    Keys (``set_keys``): ``action`` (``keys.ACTION``) and ``mask`` (``keys.MASK``); they are forwarded to q.
    The intermediate keys are those of the networks (their own ``set_keys``).

    ``forward(td, noise=None)``: ``td`` is a ``[B, T]`` batch; ``noise`` optionally fixes the reparameterisation
    noise: ``[B, n_param_sets, K, Z]`` in pretraining, ``[B, T, K, Z]`` in finetuning.

    Returns a TensorDict with ``loss_nll``, ``loss_kl_k``, ``loss_kl_z``, ``loss_norm`` (sum them for backward)
    and detached metrics: ``nll``, ``kl_k``, ``kl_z``, ``z_norm``, ``posterior_entropy``, ``prior_agreement``
    and those of :func:`skill_diagnostics`.

    Examples:
        >>> import torch
        >>> from torchrl_skills.modules.skills import make_skill_model
        >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> loss = ParameterizedSkillLoss.from_model(model)
        >>> out = loss(tiny_skill_batch(batch=2, time=5, config=model.config))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_kl_k', 'loss_kl_z', 'loss_nll', 'loss_norm']
        >>> out["skill_usage"].shape
        torch.Size([4])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read by the loss: the demo action and the valid-step mask."""

        action: object = keys.ACTION
        mask: object = keys.MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    encoder: TensorDictModuleBase
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams
    variational: TensorDictModuleBase
    variational_params: TensorDictParams
    target_variational_params: TensorDictParams
    discrete_policy: TensorDictModuleBase
    discrete_policy_params: TensorDictParams
    target_discrete_policy_params: TensorDictParams
    continuous_policy: TensorDictModuleBase
    continuous_policy_params: TensorDictParams
    target_continuous_policy_params: TensorDictParams
    subpolicy: TensorDictModuleBase
    subpolicy_params: TensorDictParams
    target_subpolicy_params: TensorDictParams

    _NETS = ("encoder", "variational", "discrete_policy", "continuous_policy", "subpolicy")

    def __init__(
        self,
        encoder: TensorDictModuleBase,
        variational: TensorDictModuleBase,
        discrete_policy: TensorDictModuleBase,
        continuous_policy: TensorDictModuleBase,
        subpolicy: TensorDictModuleBase,
        *,
        kl_k_weight: float = 0.1,
        kl_z_weight: float = 0.01,
        norm_weight: float = 0.1,
        z_term: str = "mse",
        norm_on: str = "argmax",
        skill_sampling: str = "marginal",
        gumbel_tau: float = 1.0,
        z_noise_std: float = 0.0,
        z_stat: str = "mean",
        detached_nll_weight: float = 0.0,
        finetune: bool = False,
        finetune_z: str = "mean",
        switch_threshold: float = 2.0,
        constant_threshold: float = 0.95,
        switch_weight: float = 0.0,
    ) -> None:
        if z_term not in ("kl", "mse"):
            raise ValueError(f"ParameterizedSkillLoss: z_term must be 'kl' or 'mse', got {z_term!r}.")
        if norm_on not in ("argmax", "expected"):
            raise ValueError(f"ParameterizedSkillLoss: norm_on must be 'argmax' or 'expected', got {norm_on!r}.")
        if skill_sampling not in ("marginal", "gumbel"):
            raise ValueError(
                f"ParameterizedSkillLoss: skill_sampling must be 'marginal' or 'gumbel', got {skill_sampling!r}."
            )
        if z_stat not in ("mean", "sample"):
            raise ValueError(f"ParameterizedSkillLoss: z_stat must be 'mean' or 'sample', got {z_stat!r}.")
        if finetune_z not in ("mean", "sample"):
            raise ValueError(f"ParameterizedSkillLoss: finetune_z must be 'mean' or 'sample', got {finetune_z!r}.")
        for name, value in (("kl_k_weight", kl_k_weight), ("kl_z_weight", kl_z_weight), ("norm_weight", norm_weight),
                            ("z_noise_std", z_noise_std), ("detached_nll_weight", detached_nll_weight),
                            ("switch_weight", switch_weight)):
            if not value >= 0:
                raise ValueError(f"ParameterizedSkillLoss: {name} must be >= 0, got {value}.")
        if gumbel_tau <= 0:
            raise ValueError(f"ParameterizedSkillLoss: gumbel_tau must be > 0, got {gumbel_tau}.")
        super().__init__()
        for name, net in zip(self._NETS, (encoder, variational, discrete_policy, continuous_policy, subpolicy)):
            self.convert_to_functional(net, name)
        self.kl_k_weight, self.kl_z_weight, self.norm_weight = float(kl_k_weight), float(kl_z_weight), float(norm_weight)
        self.z_term, self.norm_on, self.skill_sampling = z_term, norm_on, skill_sampling
        self.gumbel_tau, self.z_noise_std, self.finetune = float(gumbel_tau), float(z_noise_std), bool(finetune)
        self.z_stat, self.finetune_z, self.detached_nll_weight = z_stat, finetune_z, float(detached_nll_weight)
        self.switch_threshold, self.constant_threshold = float(switch_threshold), float(constant_threshold)
        self.switch_weight = float(switch_weight)
        self.reduction = "mean"

    @classmethod
    def from_model(cls, model, **kwargs) -> "ParameterizedSkillLoss":
        """Builds the loss from a :class:`~torchrl_skills.modules.skills.SkillModel`."""
        return cls(model.encoder, model.q, model.pi_k, model.pi_z, model.pi_a, **kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        fwd = {k: v for k, v in kwargs.items() if k in ("action", "mask")}
        if fwd:
            self.variational.set_keys(**{k: getattr(self.tensor_keys, k) for k in fwd})

    def set_keys(self, **kwargs) -> "ParameterizedSkillLoss":
        """Changes ``action`` / ``mask`` (also in q); returns self."""
        super().set_keys(**kwargs)
        return self

    def forward(self, tensordict: TensorDictBase, noise: torch.Tensor | None = None) -> TensorDictBase:
        if tensordict.ndim != 2:
            raise ValueError(
                f"ParameterizedSkillLoss: expected a [B, T] batch (batch_time layout), got batch_size "
                f"{tuple(tensordict.batch_size)}."
            )
        td = tensordict.copy()
        B, T = td.batch_size
        action = td.get(self.tensor_keys.action, default=None)
        if action is None:
            raise KeyError(
                f"ParameterizedSkillLoss: the batch has no action entry {self.tensor_keys.action!r}; "
                "set it with set_keys(action=...)."
            )
        mask = td.get(self.tensor_keys.mask, default=None)
        mask = torch.ones(B, T, dtype=torch.bool, device=action.device) if mask is None else mask.reshape(B, T).bool()
        qk, pzk, pkk, pak = (self.variational.tensor_keys, self.continuous_policy.tensor_keys,
                             self.discrete_policy.tensor_keys, self.subpolicy.tensor_keys)
        need_q = not self.finetune or self.kl_k_weight > 0 or self.kl_z_weight > 0
        # convert_to_functional keeps the modules' own parameters (no expansion), so the stateful modules are
        # called directly; their parameters are exposed as ``<name>_params``.
        with set_recurrent_mode(True):
            self.encoder(td)
            if need_q:
                with torch.no_grad() if self.finetune else contextlib.nullcontext():
                    self.variational(td)
            self.discrete_policy(td)
            self.continuous_policy(td)
            p_logits = td.get(pkk.logits)
            p_loc, p_scale = td.get(pzk.loc), td.get(pzk.scale)
            K, Z = p_loc.shape[-2:]
            p_logp = F.log_softmax(p_logits, -1)
            if need_q:
                q_logp = F.log_softmax(td.get(qk.logits), -1)
                q_prob = q_logp.exp()
                q_loc, q_scale = td.get(qk.loc), td.get(qk.scale)
            if not self.finetune:
                set_index = td.get(qk.set_index)
                n_sets = int(self.variational.net.n_param_sets)
                noise = _standard_noise(noise, (B, n_sets, K, Z), q_loc, "pretraining")
                eps = noise.gather(1, set_index[..., None, None].expand(B, T, K, Z))
                z = q_loc + q_scale * eps
                z_bar = q_loc if self.z_stat == "mean" else z
                w_logits, w_prob = td.get(qk.logits), q_prob
            else:
                if self.finetune_z == "sample":
                    noise = _standard_noise(noise, (B, T, K, Z), p_loc, "finetuning")
                    z = p_loc + p_scale * noise
                else:
                    z = p_loc
                z_bar = z
                w_logits, w_prob = p_logits, p_logp.exp()
            if self.skill_sampling == "gumbel":
                weights = F.gumbel_softmax(w_logits, tau=self.gumbel_tau, hard=True)
            else:
                weights = w_prob
            z_in = z + self.z_noise_std * torch.randn_like(z) if (self.z_noise_std > 0 and self.training) else z
            td.set(pak.param, z_in)
            if self.subpolicy.net.skill_embed is not None:
                td.set(pak.index, torch.arange(K, device=z.device).expand(B, T, K))
            self.subpolicy(td)
        dist = GMMGripperDistribution(**{name: td.get(key) for name, key in self.subpolicy.dist_keys().items()})
        logp_a = dist.log_prob(action.unsqueeze(-2).to(z.dtype))  # [B, T, K]
        nll_t = -(weights * logp_a).sum(-1)
        plain_nll = self._reduce_loss(nll_t, mask=mask).detach()
        if self.detached_nll_weight > 0:
            nll_t = nll_t - self.detached_nll_weight * (weights.detach() * logp_a).sum(-1)

        out = {}
        out["loss_nll"] = self._reduce_loss(nll_t, mask=mask)
        zero = torch.zeros((), device=z.device, dtype=z.dtype)
        if need_q:
            kl_k_t = (q_prob * (q_logp - p_logp)).sum(-1)
            if self.z_term == "kl":
                kl = (torch.log(p_scale / q_scale) + (q_scale**2 + (q_loc - p_loc) ** 2) / (2 * p_scale**2) - 0.5).sum(-1)
                kl_z_t = (q_prob * kl).sum(-1)
            else:
                target = z_bar if not self.finetune else q_loc
                kl_z_t = (q_prob.detach() * ((p_loc - target) ** 2).mean(-1)).sum(-1)
            kl_k, kl_z = self._reduce_loss(kl_k_t, mask=mask), self._reduce_loss(kl_z_t, mask=mask)
        else:
            kl_k = kl_z = zero
        if self.norm_on == "argmax":
            k_star = w_prob.argmax(-1)
            z_star = z_bar.gather(-2, k_star[..., None, None].expand(B, T, 1, Z)).squeeze(-2)
            norm_t = (z_star**2).sum(-1)
        else:
            norm_t = (w_prob * (z_bar**2).sum(-1)).sum(-1)
        z_norm = self._reduce_loss(norm_t, mask=mask)
        if self.switch_weight > 0 and need_q and not self.finetune:
            both = mask[:, 1:] & mask[:, :-1]
            stay = (q_prob[:, 1:] * q_prob[:, :-1]).sum(-1)
            out["loss_switch"] = self.switch_weight * self._reduce_loss(1 - stay, mask=both)
        out["loss_kl_k"] = self.kl_k_weight * kl_k
        out["loss_kl_z"] = self.kl_z_weight * kl_z
        out["loss_norm"] = self.norm_weight * z_norm
        out["nll"], out["kl_k"], out["kl_z"], out["z_norm"] = (t.detach() for t in (plain_nll, kl_k, kl_z, z_norm))

        with torch.no_grad():
            src_logp = q_logp if need_q else p_logp
            k_used = src_logp.argmax(-1)
            loc_used = q_loc if need_q else p_loc
            z_used = loc_used.gather(-2, k_used[..., None, None].expand(B, T, 1, Z)).squeeze(-2)
            out.update(skill_diagnostics(k_used, z_used, mask, K, switch_threshold=self.switch_threshold,
                                         constant_threshold=self.constant_threshold))
            ent = -(src_logp.exp() * src_logp).sum(-1)
            out["posterior_entropy"] = _masked(ent, mask).sum() / mask.sum().clamp_min(1)
            agree = (p_logp.argmax(-1) == k_used).to(z.dtype)
            out["prior_agreement"] = _masked(agree, mask).sum() / mask.sum().clamp_min(1)
        return TensorDict(out, batch_size=[])
