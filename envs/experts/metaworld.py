"""MetaWorld experts: the bundled scripted policies, given the true goal, as reset-aware TorchRL policies.

MetaWorld ships one hand-written policy per task (``metaworld.policies.ENV_POLICY_MAP[name]()``);
each parses the 39-d observation and returns a 4-d action (xyz deltas + gripper effort). ML
benchmark tasks hide the goal (``obs[-3:] = 0``); the policies need it, so the expert reads
``env.raw_obs`` of :class:`~torchrl_skills.envs.metaworld.MetaWorldWrapper`, which always holds the
true goal.

An :class:`~torchrl_skills.envs.experts.variations.ExpertVariation` changes the bundled policy's
behaviour from the outside: ``gain / 10`` scales the arm's speed (capped by ``max_speed``),
``grasp_offset`` shifts where the policy believes the object is (off-centre grasps), pauses happen when
the gripper command flips (grasp / release) with probability ``pause_prob``, and ``wobble`` adds a
smooth perturbation. ``approach_height``, ``carry_height`` and ``grasp_steps`` have no counterpart in
these policies and are ignored.

Reference:
    Yu et al., "Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement Learning", CoRL 2019.
"""
from __future__ import annotations

import numpy as np

from .base import ScriptedPolicy

__all__ = ["MetaWorldExpert", "metaworld_expert_tasks"]


def metaworld_expert_tasks() -> list[str]:
    """MetaWorld env names that have a bundled scripted policy (needs metaworld)."""
    from metaworld.policies import ENV_POLICY_MAP

    return sorted(ENV_POLICY_MAP)


class MetaWorldExpert(ScriptedPolicy):
    """A MetaWorld task's bundled scripted policy, given the true goal.

    Args:
        env: a :class:`~torchrl_skills.envs.metaworld.MetaWorldEnv` (or a TransformedEnv around one).

    Keyword Args:
        variation, seed, noise, action_key: see :class:`~torchrl_skills.envs.experts.base.ScriptedPolicy`.
        task: the MetaWorld env name (default: ``env.env_name``).

    Raises:
        ValueError: a task with no bundled policy (the supported tasks are listed).

    Examples:
        >>> from torchrl_skills.envs.metaworld import MetaWorldEnv  # doctest: +SKIP
        >>> env = MetaWorldEnv("reach-v3", cameras=())  # doctest: +SKIP
        >>> td = env.rollout(500, MetaWorldExpert(env), break_when_any_done=False)  # doctest: +SKIP
        >>> td["action"].shape  # doctest: +SKIP
        torch.Size([500, 4])
    """

    def __init__(self, env, *, variation=None, seed: int = 0, noise: float = 0.0, action_key=None,
                 record_phase: bool = False, task: str | None = None):
        # MetaWorld's policies have no phases: ``record_phase`` records nothing
        super().__init__(env, variation=variation, seed=seed, noise=noise, action_key=action_key,
                         record_phase=record_phase)
        from metaworld.policies import ENV_POLICY_MAP

        name = task if task is not None else getattr(self.env, "env_name", None)
        if name not in ENV_POLICY_MAP:
            raise ValueError(f"no MetaWorld expert for task {name!r}; supported tasks: {sorted(ENV_POLICY_MAP)}")
        self.task = name
        self._policy = ENV_POLICY_MAP[name]()
        self._reset_machine()

    def _sim_step_counter(self) -> int | None:
        elapsed = getattr(self.env, "_elapsed", None)
        if elapsed is not None:
            return int(elapsed)
        return int(getattr(self.env.base_env, "curr_path_length", 0))

    def _reset_machine(self) -> None:
        self._last_grip = None
        self._pause_left = 0
        self._wobble = np.zeros(3)

    def _act(self, raw_obs) -> np.ndarray:
        v = self.variation
        obs = np.array(raw_obs, dtype=np.float64, copy=True)
        obs[4:7] += np.asarray(v.grasp_offset)
        action = np.asarray(self._policy.get_action(obs), dtype=np.float64).copy()
        grip = action[3]
        flipped = self._last_grip is not None and np.sign(grip) != np.sign(self._last_grip)
        self._last_grip = grip
        if flipped and v.pause_prob > 0 and v.pause_steps[1] > 0 and self._rng.random() < v.pause_prob:
            self._pause_left = int(self._rng.integers(v.pause_steps[0], v.pause_steps[1] + 1))
        if self._pause_left > 0:
            self._pause_left -= 1
            action[:3] = 0.0
            return action
        arm = action[:3] * (v.gain / 10.0)
        if v.wobble > 0:
            self._wobble = 0.9 * self._wobble + np.sqrt(1 - 0.81) * self._rng.normal(0, v.wobble, 3)
            arm = arm + self._wobble
        peak = np.abs(arm).max()
        if peak > v.max_speed:
            arm = arm * (v.max_speed / peak)
        action[:3] = arm
        return action
