"""The flat acting chain of a trained skill model: encoder → π^K → k → π^Z → z → π^A → action."""
from __future__ import annotations

from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential
import torch
from torch import distributions as D

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution
from torchrl_skills.modules.skills.model import SkillModel, make_skill_model  # noqa: F401  (doctest)
from torchrl_skills.modules.skills.modules import PrevActionWriter, SelectSkillModule, _KeyedModule

__all__ = ["SkillActor", "make_skill_actor"]


class _IndependentNormal(D.Independent):
    """Diagonal Normal with ``deterministic_sample`` = loc."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__(D.Normal(loc, scale, validate_args=False), 1, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.base_dist.loc


class _Categorical(D.Categorical):
    """Categorical with ``deterministic_sample`` = argmax."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__(logits=logits, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.logits.argmax(-1)


class SkillActor(ProbabilisticTensorDictSequential):
    """The flat acting chain encoder → π^K → k → π^Z → z → π^A → action (see :func:`make_skill_actor`)."""

    def make_primers(self):
        """The env transforms the actor needs: ``Compose(InitTracker(), TensorDictPrimer(...))``.

        Append them to the env (``env.append_transform(actor.make_primers())``) so that ``env.rollout`` carries
        the recurrent states (``("recurrent_state", ...)``) and resets them at ``is_init``.
        """
        from torchrl.envs import Compose, InitTracker, TensorDictPrimer

        primers = [m.make_tensordict_primer() for m in self.modules() if isinstance(m, _KeyedModule)]
        return Compose(InitTracker(), *[p for p in primers if isinstance(p, TensorDictPrimer)])


_MODES = (None, "mode", "sample")


def _pinned(cls, mode: str | None):
    """``cls`` itself (mode None: follow the interaction type), or a subclass that always returns its mode
    (``"mode"``) or always samples (``"sample"``), whatever the interaction type."""
    if mode not in _MODES:
        raise ValueError(f"make_skill_actor: a mode must be None, 'mode' or 'sample', got {mode!r}.")
    if mode is None:
        return cls
    if mode == "mode":
        def sample(self, sample_shape=torch.Size()):
            return self.deterministic_sample.detach()

        return type(f"{cls.__name__}Mode", (cls,), {"sample": sample, "rsample": sample})
    return type(f"{cls.__name__}Sample", (cls,), {"deterministic_sample": property(lambda self: cls.sample(self))})


def make_skill_actor(
    model: SkillModel, *, deterministic: bool = False, skill: str | None = None, param: str | None = None,
    action: str | None = None,
) -> SkillActor:
    """Builds the flat acting chain from a trained :class:`SkillModel`, O(1) per step.

    encoder → π^K (writes ``PRIOR_LOGITS``) → k ~ Categorical (``keys.SKILL_INDEX``) → π^Z (``PRIOR_LOC``/
    ``PRIOR_SCALE`` for all skills) → select k (``keys.SKILL_LOC``/``SKILL_SCALE``) → z ~ Normal
    (``keys.SKILL_PARAM``) → π^A (``ACTION_*``) → action ~ GMM + gripper (``keys.ACTION``). The recurrent states
    of π^K, π^Z and π^A travel in the tensordict (``("next", "recurrent_state", ...)``); append
    ``actor.make_primers()`` (InitTracker + TensorDictPrimer) to the env for ``env.rollout``.

    Args:
        model (SkillModel): the model.

    Keyword Args:
        deterministic (bool): default interaction type: argmax k, mean z, mode action (True) or sampling (False).
            ``tensordict.nn.set_interaction_type`` / ``torchrl.envs.utils.set_exploration_type`` override it.
        skill, param, action (str or None): pin one choice whatever the interaction type: ``"mode"`` (argmax k,
            π^Z's mean z, the GMM's mode) or ``"sample"``; None follows the interaction type. The reference code
            acts with π^Z's mean z and a sampled action (``param="mode", action="sample"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> from torchrl_skills.testing.nets import tiny_skill_config, tiny_skill_batch
        >>> model = make_skill_model(tiny_skill_config())
        >>> actor = make_skill_actor(model, deterministic=True)
        >>> td = tiny_skill_batch(batch=2, time=1, config=model.config)[:, 0]
        >>> td = actor(td)
        >>> td[keys.ACTION].shape, td[keys.SKILL_INDEX].dtype, td["next", "recurrent_state", "pi_k"].shape
        (torch.Size([2, 7]), torch.int64, torch.Size([2, 1, 16]))
    """
    it = InteractionType.DETERMINISTIC if deterministic else InteractionType.RANDOM
    pik, piz, pia = model.pi_k, model.pi_z, model.pi_a
    select = SelectSkillModule().set_keys(loc=piz.tensor_keys.loc, scale=piz.tensor_keys.scale)
    sample_k = ProbabilisticTensorDictModule(
        in_keys={"logits": pik.tensor_keys.logits}, out_keys=[select.tensor_keys.index],
        distribution_class=_pinned(_Categorical, skill), default_interaction_type=it,
    )
    sample_z = ProbabilisticTensorDictModule(
        in_keys={"loc": select.tensor_keys.out_loc, "scale": select.tensor_keys.out_scale},
        out_keys=[pia.tensor_keys.param], distribution_class=_pinned(_IndependentNormal, param),
        default_interaction_type=it,
    )
    sample_a = ProbabilisticTensorDictModule(
        in_keys=pia.dist_keys(), out_keys=[keys.ACTION], distribution_class=_pinned(GMMGripperDistribution, action),
        default_interaction_type=it,
    )
    chain = [model.encoder, pik, sample_k, piz, select, sample_z, pia, sample_a]
    if pik.prev_action_dim or piz.prev_action_dim:
        if pik.tensor_keys.prev_action != piz.tensor_keys.prev_action:
            raise ValueError(
                f"make_skill_actor: π^K and π^Z read the previous action from different keys "
                f"({pik.tensor_keys.prev_action!r}, {piz.tensor_keys.prev_action!r}); use one key."
            )
        dim = max(pik.prev_action_dim, piz.prev_action_dim)
        chain.append(PrevActionWriter(dim).set_keys(prev_action=pik.tensor_keys.prev_action))
    return SkillActor(*chain, return_composite=True)
