"""Finetuning a pretrained skill model on an unseen task with (k, z) sampled from π^K / π^Z (paper A, §3.4).

The finetuning objective is :class:`~torchrl_skills.objectives.ParameterizedSkillLoss` with ``finetune=True``:
k and z come from the networks used at inference time instead of q, q gets no gradient, and the KL weights
are set to 0 by default, as the reference code (DEPS) does for LIBERO-90 tasks 80–89.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.4.
"""
from __future__ import annotations

from torch import nn

from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss

__all__ = ["make_skill_finetune_loss", "skill_finetune_parameters"]


def make_skill_finetune_loss(
    model, *, kl_k_weight: float = 0.0, kl_z_weight: float = 0.0, norm_weight: float = 0.0, **kwargs
) -> ParameterizedSkillLoss:
    """The §3.4 finetuning loss for ``model`` (a :class:`~torchrl_skills.modules.skills.SkillModel`).

    Keyword Args:
        kl_k_weight (float): weight of KL(q(k) ‖ π^K) while finetuning (DEPS: 0; q is evaluated only if > 0).
        kl_z_weight (float): weight of the z term while finetuning (DEPS: 0).
        norm_weight (float): the skill-parameter norm penalty while finetuning (DEPS: none, 0).
        **kwargs: any other keyword argument of :class:`ParameterizedSkillLoss` (e.g. ``finetune_z``).

    Examples:
        >>> from torchrl_skills.modules.skills import make_skill_model
        >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> loss = make_skill_finetune_loss(model)
        >>> loss.finetune, loss(tiny_skill_batch(2, 4, config=model.config))["loss_kl_k"].item()
        (True, 0.0)
    """
    if "finetune" in kwargs:
        raise TypeError("make_skill_finetune_loss: finetune is always True here; do not pass it.")
    return ParameterizedSkillLoss.from_model(
        model, finetune=True, kl_k_weight=kl_k_weight, kl_z_weight=kl_z_weight, norm_weight=norm_weight, **kwargs
    )


def skill_finetune_parameters(model, *, train_encoder: bool = True, train_priors: bool = True) -> list[nn.Parameter]:
    """Parameters to optimise while finetuning: π^A, plus π^K/π^Z and the encoder unless switched off; never q.

    Examples:
        >>> from torchrl_skills.modules.skills import make_skill_model
        >>> from torchrl_skills.testing.nets import tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> q_params = {id(p) for p in model.q.parameters()}
        >>> any(id(p) in q_params for p in skill_finetune_parameters(model))
        False
    """
    nets = [model.pi_a]
    if train_priors:
        nets += [model.pi_k, model.pi_z]
    if train_encoder:
        nets.append(model.encoder)
    return [p for net in nets for p in net.parameters() if p.requires_grad]
