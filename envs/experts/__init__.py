"""Scripted closed-loop experts (need the simulators) and the demo collection built on them.

:func:`make_expert` picks the expert of an env's task: a :class:`RobosuiteExpert` state machine for
robosuite tasks, MetaWorld's bundled policy (given the true goal) for MetaWorld tasks. Experts are
TorchRL policies (``policy(td) -> td`` writing ``"action"``) that read the env's privileged
``raw_obs``; they restart at every episode (see :mod:`torchrl_skills.envs.experts.base`).

Examples:
    >>> from torchrl_skills.envs import make_env  # doctest: +SKIP
    >>> env = make_env("robosuite/Lift", cameras=(), seed=0)  # doctest: +SKIP
    >>> expert = make_expert(env, variation="diverse", seed=0, noise=0.05)  # doctest: +SKIP
    >>> td = env.rollout(200, expert)  # doctest: +SKIP
    >>> bool(td["next", "success"].any())  # doctest: +SKIP
    True
    >>> "robosuite/Lift" in supported_tasks()
    True
"""
from __future__ import annotations

from .base import EXPERT_PHASE, ScriptedPolicy, episode_seed, unwrap_env
from .robosuite import PHASE_NAMES, RobosuiteExpert
from .tasks import ROBOSUITE_TASKS, TASK_ENVS, PickPlacePlan, build_plan, robosuite_env_name
from .variations import OPERATOR_STYLES, ExpertVariation, resolve_variation, sample_variation

__all__ = [
    "make_expert",
    "supported_tasks",
    "ScriptedPolicy",
    "RobosuiteExpert",
    "MetaWorldExpert",
    "PickPlacePlan",
    "ROBOSUITE_TASKS",
    "TASK_ENVS",
    "PHASE_NAMES",
    "EXPERT_PHASE",
    "build_plan",
    "robosuite_env_name",
    "ExpertVariation",
    "OPERATOR_STYLES",
    "sample_variation",
    "resolve_variation",
    "episode_seed",
    "unwrap_env",
]


def __getattr__(name):
    if name == "MetaWorldExpert":  # imported lazily: it needs metaworld
        from .metaworld import MetaWorldExpert

        return MetaWorldExpert
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def supported_tasks(suite: str | None = None) -> list[str]:
    """Registry names of the tasks :func:`make_expert` has an expert for.

    Args:
        suite: ``"robosuite"``, ``"metaworld"`` or None (both; MetaWorld only if it is installed).

    Raises:
        ValueError: an unknown suite.
    """
    if suite not in (None, "robosuite", "metaworld"):
        raise ValueError(f"unknown suite {suite!r}; expected 'robosuite', 'metaworld' or None")
    out = []
    if suite in (None, "robosuite"):
        out += [f"robosuite/{t}" for t in ROBOSUITE_TASKS]
    if suite in (None, "metaworld"):
        try:
            from .metaworld import metaworld_expert_tasks

            out += [f"metaworld/{t}" for t in metaworld_expert_tasks()]
        except ImportError:
            if suite == "metaworld":
                raise
    return out


def _suite_of(inner) -> str | None:
    module = type(inner).__module__
    if module.endswith("envs.robosuite"):
        return "robosuite"
    if module.endswith("envs.metaworld"):
        return "metaworld"
    base = getattr(inner, "base_env", None)
    base_module = type(base).__module__ if base is not None else ""
    if base_module.startswith("robosuite"):
        return "robosuite"
    if base_module.startswith("metaworld"):
        return "metaworld"
    return None


def make_expert(env, *, variation=None, seed: int = 0, noise: float = 0.0, **kwargs) -> ScriptedPolicy:
    """The scripted expert of ``env``'s task.

    Args:
        env: a :class:`~torchrl_skills.envs.robosuite.RobosuiteEnv` or
            :class:`~torchrl_skills.envs.metaworld.MetaWorldEnv`, possibly inside ``TransformedEnv``.

    Keyword Args:
        variation: ``None`` (plain expert), ``"diverse"`` (a new operator style per episode), a style
            name from :data:`OPERATOR_STYLES`, or an :class:`ExpertVariation`.
        seed: base seed of the variations and the noise.
        noise: std of Gaussian noise on every action dim (clipped to the action bounds); 0 = none.
        **kwargs: passed to the expert class (``action_key``, ``record_phase``, ``task``).

    Raises:
        ValueError: the env's task has no expert (the supported tasks are listed).
        TypeError: ``env`` is not a torchrl_skills simulator env.
    """
    inner = unwrap_env(env)
    suite = _suite_of(inner)
    if suite == "robosuite":
        task = kwargs.get("task", getattr(inner, "task", None))
        if task not in ROBOSUITE_TASKS:
            raise ValueError(f"no scripted expert for robosuite task {task!r}; supported tasks: {supported_tasks()}")
        return RobosuiteExpert(env, variation=variation, seed=seed, noise=noise, **kwargs)
    if suite == "metaworld":
        from .metaworld import MetaWorldExpert

        return MetaWorldExpert(env, variation=variation, seed=seed, noise=noise, **kwargs)
    raise TypeError(
        f"make_expert: {type(inner).__name__} is neither a robosuite nor a MetaWorld env of torchrl_skills; "
        f"supported tasks: {supported_tasks()}"
    )
