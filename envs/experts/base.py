"""The common part of every scripted expert: a reset-aware, seeded TorchRL policy over privileged state.

A scripted expert is a closed-loop state machine that reads the simulator's privileged state
(``env.raw_obs``: object and end-effector poses) rather than the TensorDict it is given, and writes
an action into that TensorDict. It is a :class:`~tensordict.nn.TensorDictModuleBase`, so it works
with ``env.rollout(policy=...)`` and TorchRL collectors on a single (unbatched) env.

**Episode boundaries.** The state machine must restart with every episode. A new episode is
detected, in this order, from:

1. an explicit :meth:`ScriptedPolicy.reset` call (collectors in this package make one per episode,
   with the episode's seed);
2. a True ``"is_init"`` entry in the input TensorDict (add ``torchrl.envs.InitTracker`` to the env);
3. a zero ``"step_count"`` entry (``torchrl.envs.StepCounter``);
4. the simulator's own step counter going backwards (robosuite ``timestep``, MetaWorld
   ``curr_path_length``): this catches ``env.rollout`` and manual ``env.reset()`` with no transform.

A reset that follows an explicit :meth:`reset` before any step is not applied twice, so calling
``policy.reset(seed)`` before ``env.rollout`` keeps that seed's variation.

**Noise.** ``noise`` adds N(0, noise²) to every action dimension, then clips to the action bounds,
with a generator reseeded at every episode from the episode seed (so episode i is reproducible on
its own, which resumable collection needs). It is the same perturbation as
``torchrl_skills.envs.shifts.NoisyPolicy`` applied to the expert.

**Phases.** An expert with a state machine names its phases in ``phase_names`` and keeps the phase in
which its last action was chosen in ``action_phase``. With ``record_phase=True`` it writes that phase
under :data:`EXPERT_PHASE` (``("expert", "phase")``, int64, shape ``()``) with every action, so demos
carry the ground-truth segmentation. Experts without phases (``phase_names = None``) write nothing.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_skills import keys

from .variations import ExpertVariation, resolve_variation

__all__ = ["ScriptedPolicy", "episode_seed", "unwrap_env", "EXPERT_PHASE"]

log = logging.getLogger(__name__)

#: the expert's phase per step in scripted demos (int64; names in the dataset metadata ``"expert_phases"``).
EXPERT_PHASE = getattr(keys, "EXPERT_PHASE", ("expert", "phase"))


def episode_seed(*parts: int) -> int:
    """A 31-bit seed derived from integers (e.g. ``(cfg.seed, task_index, episode_index)``).

    Uses NumPy's SeedSequence, so nearby inputs give unrelated seeds.

    Examples:
        >>> episode_seed(0, 1, 2) == episode_seed(0, 1, 2)
        True
        >>> episode_seed(0, 1, 2) == episode_seed(0, 2, 1)
        False
    """
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] >> 1)


def unwrap_env(env):
    """The torchrl_skills env (the one exposing ``raw_obs``) inside any ``TransformedEnv`` layers.

    Raises:
        TypeError: nothing with a ``raw_obs`` attribute was found.
    """
    seen = env
    for _ in range(16):
        if hasattr(type(seen), "raw_obs") or "raw_obs" in getattr(seen, "__dict__", {}):
            return seen
        inner = getattr(seen, "base_env", None)
        if inner is None or inner is seen:
            break
        seen = inner
    raise TypeError(
        f"{type(env).__name__} exposes no privileged state: scripted experts need a torchrl_skills env "
        "with a `raw_obs` attribute (RobosuiteEnv, MetaWorldEnv), possibly inside TransformedEnv"
    )


class ScriptedPolicy(TensorDictModuleBase):
    """Base class of the scripted experts (see the module docstring for resets and noise).

    Subclasses implement :meth:`_reset_machine` and :meth:`_act` (privileged obs dict -> action
    array), and may override :meth:`_sim_step_counter`.

    Args:
        env: the torchrl_skills env (or a ``TransformedEnv`` around it) whose ``raw_obs`` the expert reads.

    Keyword Args:
        variation: ``None`` / ``"default"`` (plain expert), ``"diverse"`` (a new operator style per
            episode), a style name, or an :class:`ExpertVariation` (kept for every episode).
        seed: base seed; episode e without an explicit seed uses ``episode_seed(seed, e)``.
        noise: std of the Gaussian action noise (0 = none), see the module docstring.
        action_key: where the action is written.
        record_phase: also write the phase of each action under ``phase`` (:data:`EXPERT_PHASE`), if the
            expert has phases.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the expert reads (episode markers) and writes (the action, and the phase if recorded)."""

        action: object = keys.ACTION
        phase: object = EXPERT_PHASE
        is_init: object = keys.IS_INIT
        step_count: object = keys.STEP

    default_keys = _AcceptedKeys()
    #: names of the expert's phases (indexed by ``action_phase``); None: an expert without phases.
    phase_names: tuple[str, ...] | None = None
    #: the phase in which the last action was chosen (None before the first action / without phases).
    action_phase: int | None = None

    def __init__(self, env, *, variation=None, seed: int = 0, noise: float = 0.0, action_key=None,
                 record_phase: bool = False):
        super().__init__()
        if not math.isfinite(noise) or noise < 0:  # noise=nan silently collected noise-free demos
            raise ValueError(f"noise must be a finite std >= 0 (an action-noise std), got {noise}")
        self.env = unwrap_env(env)
        self._variation_spec = variation
        resolve_variation(variation, 0)  # validate early
        self.seed = int(seed)
        self.noise = float(noise)
        self._tensor_keys = self._AcceptedKeys()
        if action_key is not None:
            self._tensor_keys.action = action_key
        self.record_phase = bool(record_phase) and self.phase_names is not None
        self.in_keys = []
        self.out_keys = self._declared_out_keys()
        self._episode = -1
        self._fresh = False
        self._last_counter = None
        self.variation: ExpertVariation = resolve_variation(variation, seed)
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng(seed)
        self.low, self.high = self._action_bounds()

    # ------------------------------------------------------------------ keys
    def _declared_out_keys(self) -> list:
        return [self._tensor_keys.action] + ([self._tensor_keys.phase] if self.record_phase else [])

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        return self._tensor_keys

    def set_keys(self, **kwargs) -> "ScriptedPolicy":
        """Change the keys read/written (``action``, ``phase``, ``is_init``, ``step_count``); returns self.

        Raises:
            ValueError: an unknown key name.
        """
        for name, value in kwargs.items():
            if not hasattr(self._tensor_keys, name):
                raise ValueError(f"{type(self).__name__}.set_keys: unknown key {name!r}; valid: action, phase, is_init, step_count")
            setattr(self._tensor_keys, name, value)
        self.out_keys = self._declared_out_keys()
        return self

    # ---------------------------------------------------------------- resets
    def reset(self, seed: int | None = None) -> "ScriptedPolicy":
        """Start a new episode: restart the state machine, draw the episode's variation and noise stream.

        Args:
            seed: the episode's seed (default: derived from the base seed and the episode counter).
        """
        self._episode += 1
        if seed is None:
            seed = episode_seed(self.seed, self._episode)
        self.episode_seed_value = int(seed)
        self._rng = np.random.default_rng([int(seed), 1])
        self._noise_rng = np.random.default_rng([int(seed), 2])
        self.variation = resolve_variation(self._variation_spec, int(seed))
        self._fresh = True
        self._last_counter = None
        self._reset_machine()
        return self

    def _sim_step_counter(self) -> int | None:
        """The simulator's step count in the current episode (None if unknown)."""
        return None

    def _is_new_episode(self, td: TensorDictBase | None) -> bool:
        if self._episode < 0:
            return True
        if td is not None:
            is_init = td.get(self._tensor_keys.is_init, None)
            if is_init is not None and bool(torch.as_tensor(is_init).any()):
                return True
            step = td.get(self._tensor_keys.step_count, None)
            if step is not None and bool((torch.as_tensor(step) == 0).all()):
                return True
        counter = self._sim_step_counter()
        return counter is not None and self._last_counter is not None and counter < self._last_counter

    # ---------------------------------------------------------------- acting
    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        spec = getattr(self.env, "action_spec", None)
        low = getattr(getattr(spec, "space", None), "low", None)
        high = getattr(getattr(spec, "space", None), "high", None)
        if low is None or high is None:
            raise TypeError(f"{type(self.env).__name__}.action_spec has no bounds; scripted experts need a bounded action spec")
        return np.asarray(low.cpu(), dtype=np.float64).reshape(-1), np.asarray(high.cpu(), dtype=np.float64).reshape(-1)

    def act(self, raw_obs: dict) -> np.ndarray:
        """One action (float64 array) from the privileged observation, noise included."""
        action = np.asarray(self._act(raw_obs), dtype=np.float64)
        if self.noise > 0:
            action = action + self._noise_rng.normal(0.0, self.noise, size=action.shape)
        return np.clip(action, self.low, self.high)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._is_new_episode(tensordict) and not self._fresh:
            self.reset()
        self._fresh = False
        self._last_counter = self._sim_step_counter()
        action = self.act(self.env.raw_obs)
        spec = self.env.action_spec
        value = torch.as_tensor(action, dtype=spec.dtype, device=spec.device).reshape(spec.shape)
        tensordict.set(self._tensor_keys.action, value)
        if self.record_phase:
            phase = -1 if self.action_phase is None else int(self.action_phase)
            tensordict.set(self._tensor_keys.phase, torch.tensor(phase, dtype=torch.int64, device=spec.device))
        return tensordict

    # ------------------------------------------------------------- subclass
    def _reset_machine(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _act(self, raw_obs: dict) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError
