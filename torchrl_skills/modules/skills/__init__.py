"""Parameterized-skill model (paper A): the public names, gathered from the files that hold them.

* :mod:`~torchrl_skills.modules.skills.networks` — the math (plain ``nn.Module``s): q, π^K, π^Z, π^A.
* :mod:`~torchrl_skills.modules.skills.modules` — their TensorDict wrappers (sequence / step mode, recurrent state).
* :mod:`~torchrl_skills.modules.skills.config` — :class:`SkillModelConfig` (sizes, variants, defaults).
* :mod:`~torchrl_skills.modules.skills.model` — :class:`SkillModel` and :func:`make_skill_model`.
* :mod:`~torchrl_skills.modules.skills.actor` — :func:`make_skill_actor`, the O(1)-per-step acting chain.

``from torchrl_skills.modules.skills import X`` keeps working for every name below.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3 and Appendix C.1.
"""
from __future__ import annotations

from torchrl_skills.modules.skills.actor import SkillActor, make_skill_actor
from torchrl_skills.modules.skills.config import SkillModelConfig
from torchrl_skills.modules.skills.model import SkillModel, encoder_from_config, make_skill_model
from torchrl_skills.modules.skills.modules import (
    ACTION_GRIPPER_LOGITS, ACTION_LOC, ACTION_LOGITS, ACTION_SCALE, HIDDEN_PI_A_C, HIDDEN_PI_A_H, HIDDEN_PI_K,
    HIDDEN_PI_Z, POSTERIOR_INDEX, POSTERIOR_LOC, POSTERIOR_LOGITS, POSTERIOR_PARAM, POSTERIOR_SCALE,
    POSTERIOR_SET_INDEX, PREV_ACTION, PRIOR_LOC, PRIOR_LOGITS, PRIOR_SCALE, ContinuousSkillModule, DiscreteSkillModule,
    PrevActionWriter, SelectSkillModule, SubpolicyModule, VariationalModule,
)
from torchrl_skills.modules.skills.networks import (
    ContinuousSkillPolicy, DiscreteSkillPolicy, Subpolicy, VariationalNetwork, masked_mean,
)

__all__ = [
    "POSTERIOR_LOGITS", "POSTERIOR_LOC", "POSTERIOR_SCALE", "POSTERIOR_SET_INDEX", "POSTERIOR_INDEX", "POSTERIOR_PARAM",
    "PRIOR_LOGITS", "PRIOR_LOC", "PRIOR_SCALE", "ACTION_LOGITS", "ACTION_LOC", "ACTION_SCALE", "ACTION_GRIPPER_LOGITS",
    "HIDDEN_PI_K", "HIDDEN_PI_Z", "HIDDEN_PI_A_H", "HIDDEN_PI_A_C", "PREV_ACTION", "PrevActionWriter",
    "VariationalNetwork", "DiscreteSkillPolicy", "ContinuousSkillPolicy", "Subpolicy", "VariationalModule",
    "DiscreteSkillModule", "ContinuousSkillModule", "SelectSkillModule", "SubpolicyModule", "SkillModelConfig",
    "SkillModel", "SkillActor", "make_skill_model", "encoder_from_config", "make_skill_actor", "masked_mean",
]
