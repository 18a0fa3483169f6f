"""robosuite as a TorchRL env: :class:`RobosuiteWrapper` (around a live robosuite env) and :class:`RobosuiteEnv`.

Follows ``torchrl/envs/libs/libero.py`` (same keys, same ``success`` / ``language_instruction`` entries)
with the project's keys from :mod:`torchrl_skills.keys`.

Output keys (defaults):

- camera images, uint8 ``(3, H, W)`` and upright (robosuite renders in the OpenGL convention, bottom row
  first; the env flips rows once). The **camera -> key rule**: the first camera whose name does not contain
  ``"eye_in_hand"`` -> ``("observation", "image")``; the first ``*eye_in_hand*`` camera ->
  ``("observation", "wrist_image")``; every other camera -> ``("observation", f"{camera}_image")``.
  ``image_keys={camera: key}`` overrides any of these.
- ``("observation", "state")``: float32, the robosuite obs keys in ``state_keys`` concatenated; default
  ``("robot0_joint_pos", "robot0_gripper_qpos")`` = 7 + 2 dims for Panda, as LIBERO and DEPS.
- ``("observation", "object_state")``: float32 ``(23,)``, in the task-agnostic **slot layout**
  (``object_state_layout="slots"``, default), the same meaning in every task
  (:data:`~torchrl_skills.envs._common.OBJECT_STATE_SLOTS` names the slices):

  ========  ==================  ============================================================
  slice     slot                meaning
  ========  ==================  ============================================================
  0:3       ``object_pos``      position of the object to manipulate
  3:7       ``object_quat``     its quaternion (robosuite's x, y, z, w)
  7:10      ``object_to_eef``   object position minus gripper (eef) position
  10:13     ``target_pos``      place target: PickPlace the point of the target bin quadrant
                                the expert aims for; Stack the top of the other cube;
                                NutAssembly the peg; Lift the cube's start position (recorded
                                at reset) + (0, 0, lift height)
  13:16     ``target_to_object``  target position minus object position
  16:19     ``second_pos``      position of the second object (Stack: the other cube), else 0
  19:23     ``second_quat``     its quaternion, else 0
  ========  ==================  ============================================================

  The slots come from the task's plan (:mod:`torchrl_skills.envs.experts.tasks`), the one its
  scripted expert follows. ``object_state_layout="raw"`` gives robosuite's own ``object-state``
  vector instead (its size and entries differ per task); tasks without a plan (Door) need it.
- ``"success"``: bool ``(1,)``, at every step (reset included): the task plan's own check for task
  variations (``"LiftHigh"``, ``"StackGreenOnRed"``, ...), else robosuite's ``env._check_success()``.
- ``"language_instruction"``: the task text (NonTensor) from :mod:`torchrl_skills.envs.registry`.
- ``"task_id"``: int64 ``(1,)``, only when ``task_id=`` is given.
- ``"reward"``: robosuite's own reward. With robosuite's defaults (``reward_shaping=False``,
  ``reward_scale=1``) that is the sparse success reward: 1.0 on steps where the task is solved, else 0.
  Pass ``env_kwargs={"reward_shaping": True}`` for robosuite's dense reward.
- ``"done"`` / ``"terminated"`` / ``"truncated"``: TorchRL semantics. ``terminated`` = success when
  ``terminate_on_success=True`` (default False: episodes run to the horizon, success is still reported);
  ``truncated`` = the horizon was reached without termination.

Actions: 7-d, bounded in [-1, 1] (robosuite's default OSC_POSE controller: 6 arm deltas + gripper).

For scripted experts the env exposes ``base_env`` (the robosuite env), ``raw_obs`` (the last robosuite
observation dict, numpy, refreshed on every reset / step), ``task_plan`` (the task's plan, rebuilt at every
reset; None without one), ``task``, ``robot`` and ``language_instruction``.

Tasks are robosuite env names or **variations** of them (:data:`~torchrl_skills.envs.experts.tasks.TASK_ENVS`:
``"LiftHigh"`` runs in ``Lift``, ``"PickPlaceCanToBreadBin"`` in ``PickPlaceCan``, ...).

Performance notes (2-core CPU, llvmpipe): ``hard_reset=False`` (default) resets in about 0.14 s instead of
2.2 s; ``render_quality="fast"`` (default) turns MSAA and reflections off, a step with two 84x84 cameras
drops from about 110 ms to 27 ms; ``cameras=()`` gives a state-only env that never renders. Several envs
can live in one process: their render contexts are guarded (see :mod:`torchrl_skills.envs._gl`).
Per step the wrapper reads robosuite's own step observation once, builds its outputs from fresh numpy
buffers in unchecked TensorDicts on the env's device, and skips torchrl's output post-processing
(:class:`~torchrl_skills.envs._common.FastStepMixin`); ``benchmarks/bench_robosuite_env.py`` measures what
is left against raw robosuite, and compares ``rollout`` with hand loops.
"""
from __future__ import annotations

import importlib.util
import logging
import os
import re
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.common import _EnvWrapper

from torchrl_skills import keys
from torchrl_skills.utils.errors import MissingDependencyError
import torchrl_skills.envs._gl as _gl
from torchrl_skills.data.hdf5 import register_robomimic_env_args
from torchrl_skills.envs._common import (
    OBJECT_STATE_DIM,
    OBJECT_STATE_LAYOUTS,
    OBJECT_STATE_SLOTS,
    FastStepMixin,
    apply_shift_knobs,
    assign_camera_keys,
    check_object_state_layout,
    check_render_quality,
    done_spec,
    action_array,
    flag,
    float_scalar,
    step_output,
)
from torchrl_skills.envs.experts.tasks import ROBOSUITE_TASKS, TASK_ENVS, PickPlacePlan, build_plan, robosuite_env_name
from torchrl_skills.envs.shifts import CameraOrbit, ColorRandomizer

__all__ = [
    "RobosuiteWrapper",
    "RobosuiteEnv",
    "camera_keys",
    "slot_object_state",
    "DEFAULT_STATE_KEYS",
    "DEFAULT_CAMERAS",
    "OBJECT_STATE_SLOTS",
    "OBJECT_STATE_LAYOUTS",
    "OBJECT_STATE_DIM",
]

log = logging.getLogger(__name__)

_has_robosuite = importlib.util.find_spec("robosuite") is not None

#: joint positions (7) + gripper qpos (2) for Panda, as LIBERO and DEPS.
DEFAULT_STATE_KEYS = ("robot0_joint_pos", "robot0_gripper_qpos")
DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")


class _OncePerProcess(logging.Filter):
    """Lets each distinct robosuite warning through once, and drops its per-build INFO chatter."""

    def __init__(self):
        super().__init__()
        self.seen: set = set()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return False
        msg = record.getMessage()
        if msg in self.seen:
            return False
        self.seen.add(msg)
        return True


def quiet_robosuite_logs() -> None:
    """robosuite logs "Loading controller configuration" on every env build and its warnings twice (its own
    handler, then the root's). Keep each warning once per process and drop the INFO lines; set
    ``TORCHRL_SKILLS_ROBOSUITE_LOGS=all`` to see robosuite's logs unchanged. Idempotent."""
    if os.environ.get("TORCHRL_SKILLS_ROBOSUITE_LOGS", "").lower() == "all":
        return
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _OncePerProcess) for f in logger.filters):
        logger.addFilter(_OncePerProcess())
    logger.propagate = False  # its own console handler prints it; the root handler would print it again


def _import_robosuite():
    if not _has_robosuite:
        raise MissingDependencyError("robosuite is not installed: pip install robosuite==1.5.2 'mujoco>=3.3,<3.4'")
    _gl.setup_gl_backend()
    quiet_robosuite_logs()
    import robosuite

    check_robosuite_version(robosuite)
    return robosuite


#: the robosuite releases these envs run on (the project's pin is 1.5.2).
SUPPORTED_ROBOSUITE = "1.5"


def check_robosuite_version(robosuite) -> None:
    """Raise a clear error when the imported robosuite is not 1.5.x.

    The LIBERO profile (:mod:`torchrl_skills.envs.libero`) puts robosuite 1.4.0 first on ``PYTHONPATH``; in such a
    process robosuite's 1.5 API (composite controllers, ``env.rng``, ...) is missing and these envs cannot work.

    Raises:
        ImportError: another robosuite version is imported.
    """
    version = str(getattr(robosuite, "__version__", "unknown"))
    if version.split(".")[:2] != SUPPORTED_ROBOSUITE.split("."):
        raise MissingDependencyError(
            f"torchrl_skills.envs.robosuite needs robosuite {SUPPORTED_ROBOSUITE}.x, but robosuite {version} is imported "
            f"(from {getattr(robosuite, '__file__', '?')}). This process runs the LIBERO profile (robosuite 1.4.0 first "
            "on PYTHONPATH, scripts/with_libero.sh): build LIBERO tasks here (make_env('libero/...')) and robosuite "
            "tasks in a process without it."
        )


def camera_keys(cameras: Sequence[str], image_keys: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Map cameras to TensorDict keys with the documented rule.

    The first camera that is not an eye-in-hand camera -> ``keys.IMAGE``; the first ``*eye_in_hand*``
    camera -> ``keys.WRIST_IMAGE``; any other -> ``("observation", f"{camera}_image")``. ``image_keys``
    overrides the key of the cameras it names.

    Raises:
        ValueError: ``image_keys`` names a camera that is not in ``cameras``, or two cameras share a key.

    Examples:
        >>> camera_keys(["agentview", "robot0_eye_in_hand", "frontview"])
        {'agentview': ('observation', 'image'), 'robot0_eye_in_hand': ('observation', 'wrist_image'), 'frontview': ('observation', 'frontview_image')}
        >>> camera_keys(["frontview"], image_keys={"frontview": "pixels"})
        {'frontview': 'pixels'}
    """
    return assign_camera_keys(cameras, image_keys, lambda cam: "eye_in_hand" in cam)


_S_OBJ_POS, _S_OBJ_QUAT, _S_OBJ_TO_EEF, _S_TARGET, _S_TARGET_TO_OBJ, _S_SECOND_POS, _S_SECOND_QUAT = (
    OBJECT_STATE_SLOTS[name]
    for name in ("object_pos", "object_quat", "object_to_eef", "target_pos", "target_to_object", "second_pos", "second_quat")
)


def slot_object_state(plan: PickPlacePlan, env, raw: Mapping[str, np.ndarray]) -> np.ndarray:
    """The 23-d slot-layout object state (:data:`OBJECT_STATE_SLOTS`) of a task plan, from a raw robosuite obs.

    Runs every step: the entries are written into one float32 array (differences taken in float64, then
    every entry rounded to float32 once).

    Args:
        plan: the task's plan (``env.task_plan`` of a :class:`RobosuiteWrapper`).
        env: the robosuite env.
        raw: a robosuite observation dict (privileged: ``<obj>_pos``, ``<obj>_quat``, ``robot0_eef_pos``).

    Returns:
        a float32 array of shape ``(23,)``.
    """
    out = np.empty(OBJECT_STATE_DIM, dtype=np.float32)
    pos = np.asarray(raw[f"{plan.obj}_pos"], dtype=np.float64)
    target = plan.place_target(env, raw)
    out[_S_OBJ_POS] = pos
    out[_S_OBJ_QUAT] = raw[f"{plan.obj}_quat"]
    out[_S_OBJ_TO_EEF] = pos - np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
    out[_S_TARGET] = target
    out[_S_TARGET_TO_OBJ] = target - pos
    if plan.second_obj is not None:
        out[_S_SECOND_POS] = raw[f"{plan.second_obj}_pos"]
        out[_S_SECOND_QUAT] = raw[f"{plan.second_obj}_quat"]
    else:
        out[_S_SECOND_POS.start:] = 0.0
    return out


def _default_instruction(task: str) -> str:
    return " ".join(re.findall(r"[A-Z][a-z]*|[a-z]+|\d+", task)).lower()


class RobosuiteWrapper(FastStepMixin, _EnvWrapper):
    """A live robosuite env as a TorchRL env (keys, flags and GL handling described in the module doc).

    GitHub: https://github.com/ARISE-Initiative/robosuite

    Args:
        env: a robosuite env (``robosuite.make(...)``). Give it ``ignore_done=True`` to let this wrapper
            own the horizon; otherwise the horizon is capped at the robosuite env's.

    Keyword Args:
        task (str, optional): the task name, a variation of the robosuite env's task (``"LiftHigh"`` around a
            ``Lift`` env); default the robosuite env's class name.
        object_state_layout (str): ``"slots"`` (default: the task-agnostic 23-d layout of the module doc) or
            ``"raw"`` (robosuite's ``object-state`` vector).
        image_keys (dict, optional): camera -> key overrides of the camera -> key rule.
        state_keys (sequence of str, optional): robosuite obs keys concatenated into ``("observation","state")``.
            Default :data:`DEFAULT_STATE_KEYS`.
        horizon (int, optional): truncation horizon in env steps; default the robosuite env's ``horizon``.
        terminate_on_success (bool): end episodes (``terminated=True``) on success. Default False.
        render_quality (str): ``"fast"`` (MSAA and reflections off, about 4x faster on CPU) or
            ``"default"`` (robosuite's settings).
        camera_shift (CameraOrbit, optional): re-applied after every reset (a hard reset loses edits; they are
            re-applied on the new model).
        color_shift (ColorRandomizer, optional): re-applied (re-drawn) after every reset.
        language_instruction (str, optional): the task text; default from the task registry.
        task_id (int, optional): adds an int64 ``"task_id"`` entry of shape (1,).
        seed (int, optional): seeds the placement / robot-noise rng and the shift rng (see :meth:`set_seed`).
        device: device of the output tensordicts.

    Examples:
        >>> import robosuite  # doctest: +SKIP
        >>> raw = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=False,
        ...                      use_camera_obs=False, ignore_done=True, hard_reset=False)  # doctest: +SKIP
        >>> env = RobosuiteWrapper(raw, horizon=50)  # doctest: +SKIP
        >>> env.rollout(3)["next", "observation", "state"].shape  # doctest: +SKIP
        torch.Size([3, 9])
    """

    git_url = "https://github.com/ARISE-Initiative/robosuite"
    libname = "robosuite"

    def __init__(
        self,
        env=None,
        *,
        task: str | None = None,
        object_state_layout: str = "slots",
        image_keys: Mapping[str, Any] | None = None,
        state_keys: Sequence[str] | None = None,
        horizon: int | None = None,
        terminate_on_success: bool = False,
        render_quality: str = "fast",
        camera_shift: CameraOrbit | None = None,
        color_shift: ColorRandomizer | None = None,
        language_instruction: str | None = None,
        task_id: int | None = None,
        seed: int | None = None,
        **kwargs,
    ):
        check_render_quality(render_quality)
        check_object_state_layout(object_state_layout)
        if camera_shift is not None and not isinstance(camera_shift, CameraOrbit):
            raise TypeError(f"camera_shift must be a CameraOrbit, got {type(camera_shift).__name__}")
        if color_shift is not None and not isinstance(color_shift, ColorRandomizer):
            raise TypeError(f"color_shift must be a ColorRandomizer, got {type(color_shift).__name__}")
        if horizon is not None and int(horizon) <= 0:
            raise ValueError(f"horizon must be > 0, got {horizon}")
        if state_keys is not None and isinstance(state_keys, str):
            raise TypeError(f"state_keys must be a sequence of robosuite obs keys, got the string {state_keys!r}")
        self._task_arg = task
        self.object_state_layout = object_state_layout
        self.task_plan: PickPlacePlan | None = None
        self._image_key_overrides = dict(image_keys or {})
        self.proprio_keys = tuple(state_keys) if state_keys is not None else DEFAULT_STATE_KEYS
        self._horizon_arg = horizon
        self.terminate_on_success = bool(terminate_on_success)
        self.render_quality = render_quality
        self.camera_shift = camera_shift
        self.color_shift = color_shift
        self._instruction_arg = language_instruction
        self.task_id = None if task_id is None else int(task_id)
        self._shift_rng = np.random.default_rng(seed)
        self.raw_obs: dict[str, np.ndarray] = {}
        #: what the shift knobs drew at the last reset (camera_yaw / camera_pitch in degrees, colors).
        self.shift_params: dict[str, Any] = {}
        self._elapsed = 0
        if env is not None:
            kwargs["env"] = env
        super().__init__(**kwargs)
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ plumbing
    @property
    def lib(self):
        return _import_robosuite()

    @property
    def base_env(self):
        """The wrapped robosuite env."""
        return self._env

    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("RobosuiteWrapper needs a robosuite env: RobosuiteWrapper(robosuite.make(...)), or use RobosuiteEnv")
        import robosuite
        from robosuite.environments.base import MujocoEnv

        check_robosuite_version(robosuite)
        if not isinstance(kwargs["env"], MujocoEnv):
            raise TypeError(f"RobosuiteWrapper expects a robosuite MujocoEnv, got {type(kwargs['env']).__name__}")

    def _build_env(self, env, **kwargs):
        self._guard(env)
        return env

    def _guard(self, env) -> bool:
        """Guard the env's render context (and make it fast); True when something changed."""
        ctx = getattr(env.sim, "_render_context_offscreen", None)
        if ctx is None:
            return False
        changed = type(ctx) is not _gl._robosuite_guarded_class()
        fast = self.render_quality == "fast"
        if fast and env.sim.model.vis.quality.offsamples != 0:
            changed = True
        _gl.guard_robosuite_context(env.sim, fast=fast)
        return changed

    def _init_env(self) -> None:
        pass

    # ------------------------------------------------------------------ specs
    def _make_specs(self, env) -> None:
        from robosuite import macros

        self._flip = macros.IMAGE_CONVENTION == "opengl"
        self.cameras = tuple(env.camera_names) if env.use_camera_obs else ()
        self.image_keys = camera_keys(self.cameras, self._image_key_overrides)
        sim_task = type(env).__name__
        self.task = self._task_arg if self._task_arg is not None else sim_task
        if robosuite_env_name(self.task) != sim_task:
            raise ValueError(
                f"task {self.task!r} runs in robosuite's {robosuite_env_name(self.task)!r}, but the env is a {sim_task!r}; "
                f"variations of {sim_task!r}: {[v for v, e in TASK_ENVS.items() if e == sim_task]}"
            )
        if self.object_state_layout == "slots" and self.task not in ROBOSUITE_TASKS:
            raise ValueError(
                f"robosuite task {self.task!r} has no object-state slot layout (tasks with one: {sorted(ROBOSUITE_TASKS)}); "
                "pass object_state_layout='raw'"
            )
        self.robot = env.robots[0].name if len(env.robots) == 1 else tuple(r.name for r in env.robots)
        horizon = self._horizon_arg if self._horizon_arg is not None else self._default_horizon(env)
        if not env.ignore_done and horizon > env.horizon:
            log.warning("horizon %d > the robosuite env's horizon %d (ignore_done=False): capped", horizon, env.horizon)
            horizon = env.horizon
        self.horizon = int(horizon)
        self.language_instruction = self._instruction_arg or self._default_instruction()
        obs = env.reset()
        self._start_episode(obs)
        missing = [k for k in self.proprio_keys if k not in obs]
        if missing:
            valid = [k for k, v in obs.items() if np.ndim(v) <= 1]
            raise ValueError(f"state_keys {missing} are not robosuite observations of {self.task}; valid keys: {valid}")
        if self.object_state_layout == "slots" and f"{self.task_plan.obj}_pos" not in obs:
            raise ValueError(
                f"the 'slots' object state of {self.task} reads robosuite's {self.task_plan.obj}_pos / _quat observations, "
                "which this env does not make (use_object_obs=False?); keep use_object_obs=True or pass object_state_layout='raw'"
            )
        self._has_object_state = self.object_state_layout == "slots" or "object-state" in obs
        # where each state key goes in ("observation", "state"): filled in place each step (no concatenate)
        self._state_slices, start = [], 0
        for k in self.proprio_keys:
            self._state_slices.append((k, slice(start, start + int(np.size(obs[k])))))
            start += int(np.size(obs[k]))
        self._state_dim = state_dim = start
        # images under "observation" go into its sub-tensordict; any other key is set afterwards
        self._nested_image_keys = {
            cam: key[1] for cam, key in self.image_keys.items()
            if isinstance(key, tuple) and len(key) == 2 and key[0] == keys.OBSERVATION
        }
        observation = Composite(
            {keys.STATE[1]: Unbounded(shape=(state_dim,), dtype=torch.float32, device=self.device)},
            shape=(),
            device=self.device,
        )
        if self._has_object_state:
            dim = OBJECT_STATE_DIM if self.object_state_layout == "slots" else np.size(obs["object-state"])
            observation[keys.OBJECT_STATE[1]] = Unbounded(shape=(int(dim),), dtype=torch.float32, device=self.device)
        spec = Composite(
            {
                keys.OBSERVATION: observation,
                keys.LANGUAGE: NonTensor(shape=(), example_data=self.language_instruction, device=self.device),
                keys.SUCCESS: Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            },
            shape=(),
            device=self.device,
        )
        for cam, key in self.image_keys.items():
            h, w = obs[f"{cam}_image"].shape[:2]
            spec[key] = Unbounded(shape=(3, h, w), dtype=torch.uint8, device=self.device)
        if self.task_id is not None:
            spec[keys.TASK_ID] = Unbounded(shape=(1,), dtype=torch.int64, device=self.device)
        self.observation_spec = spec
        low, high = env.action_spec
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32),
            high=torch.as_tensor(high, dtype=torch.float32),
            shape=(len(low),),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = done_spec(self.device)

    def _registry_spec(self):
        from torchrl_skills.envs._task_table import TASKS

        return TASKS.get(f"robosuite/{self.task}")

    def _default_horizon(self, env) -> int:
        spec = self._registry_spec()
        return spec.horizon if spec is not None else int(env.horizon)

    def _default_instruction(self) -> str:
        spec = self._registry_spec()
        return spec.language_instruction if spec is not None else _default_instruction(self.task)

    # ------------------------------------------------------------------ data
    def _start_episode(self, obs: dict) -> None:
        """Record the reset observation and rebuild the task plan from it (Lift's target = start + height)."""
        self.raw_obs = obs
        self.task_plan = build_plan(self.task, self._env, obs) if self.task in ROBOSUITE_TASKS else None

    def _success(self) -> bool:
        if self.task_plan is not None:
            return self.task_plan.check_success(self._env, self.raw_obs)
        return bool(self._env._check_success())

    def _object_state(self, obs: dict) -> np.ndarray:
        if self.object_state_layout == "slots":
            return slot_object_state(self.task_plan, self._env, obs)
        return np.asarray(obs["object-state"], dtype=np.float32)

    def _state(self, obs: dict) -> np.ndarray:
        # the state keys written in place into one float32 array (the same float64 -> float32 rounding
        # as concatenating, then casting)
        state = np.empty(self._state_dim, dtype=np.float32)
        for key, sl in self._state_slices:
            state[sl] = obs[key]
        return state

    def _read_image(self, image: np.ndarray) -> torch.Tensor:
        if self._flip:
            image = image[::-1]
        return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))

    def _read_obs(self, obs: dict, success: bool, flags: dict | None = None) -> TensorDictBase:
        """The output TensorDict of a reset (``flags=None``: done flags all False) or a step.

        Runs every step: one float32 array per low-dimensional entry filled in place, one
        ``torch.from_numpy`` each, and one unchecked TensorDict per level (the specs are checked by
        ``check_env_specs`` in the tests instead).
        """
        observation = {keys.STATE[1]: torch.from_numpy(self._state(obs))}
        if self._has_object_state:
            observation[keys.OBJECT_STATE[1]] = torch.from_numpy(self._object_state(obs))
        root, others = {keys.SUCCESS: flag(success)}, []
        for cam, key in self.image_keys.items():
            image = self._read_image(obs[f"{cam}_image"])
            name = self._nested_image_keys.get(cam)
            if name is not None:
                observation[name] = image
            elif isinstance(key, str):
                root[key] = image
            else:
                others.append((key, image))
        root[keys.LANGUAGE] = self._language_data()
        if self.task_id is not None:
            root[keys.TASK_ID] = torch.from_numpy(np.array([self.task_id], dtype=np.int64))
        if flags is None:
            root[keys.DONE], root[keys.TERMINATED], root[keys.TRUNCATED] = flag(False), flag(False), flag(False)
        else:
            root.update(flags)
        return step_output(observation, root, others, self.device)

    def _apply_shifts(self) -> bool:
        sim = self._env.sim
        self.shift_params = apply_shift_knobs(
            self.camera_shift, self.color_shift, sim.model._model, sim.data._data, self._shift_rng, self._shift_rng
        )
        return bool(self.shift_params)

    def render_images(self) -> TensorDictBase:
        """Re-render every camera at the current simulator state (no step), with the env's keys and layout.

        Returns:
            a TensorDict of uint8 ``(3, H, W)`` images (empty for a state-only env).
        """
        out = TensorDict({}, batch_size=[])
        if self.cameras:
            obs = self._env._get_observations(force_update=True)
            for cam, key in self.image_keys.items():
                out.set(key, self._read_image(obs[f"{cam}_image"]))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self.__dict__.get("is_closed", False):
            raise RuntimeError(f"{type(self).__name__}({getattr(self, 'task', None) or getattr(self, 'env_name', '')!r}) is "
                               "closed; build a new env to reset it")
        obs = self._env.reset()
        rerender = self._guard(self._env)  # a hard reset rebuilt the sim and its render context
        rerender = self._apply_shifts() or rerender
        if rerender and self.cameras:
            obs = self._env._get_observations(force_update=True)
        self._start_episode(obs)
        self._elapsed = 0
        return self._read_obs(obs, self._success())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = action_array(tensordict.get(keys.ACTION)).astype(np.float64)
        obs, reward, _, _ = self._env.step(action)  # robosuite's step already gathered the observations
        # plain attributes, set past nn.Module.__setattr__ (a few us each, every step)
        attrs = self.__dict__
        attrs["raw_obs"] = obs
        attrs["_elapsed"] = elapsed = attrs["_elapsed"] + 1
        success = self._success()
        terminated = success and self.terminate_on_success
        truncated = elapsed >= self.horizon and not terminated
        flags = {
            keys.REWARD: float_scalar(float(reward)),
            keys.TERMINATED: flag(terminated),
            keys.TRUNCATED: flag(truncated),
            keys.DONE: flag(terminated or truncated),
        }
        return self._read_obs(obs, success, flags)

    def _set_seed(self, seed: int | None) -> None:
        """Seed resets: robosuite 1.5 shares ``env.rng`` with its placement samplers and robot init noise,
        so the generator is reseeded *in place*. The shift knobs draw from a second generator.

        Model-level draws (e.g. Lift's cube size) happen when robosuite builds the model, so they follow
        the constructor's ``seed`` (and, with ``hard_reset=True``, every reset's).
        """
        if seed is None:
            return
        self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._shift_rng = np.random.default_rng([int(seed), 1])

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the robosuite env and free its render context (in its own GL context)."""
        if self.__dict__.get("is_closed", True) is False:
            env = self.__dict__.get("_env")
            ctx = getattr(getattr(env, "sim", None), "_render_context_offscreen", None)
            if ctx is not None and hasattr(ctx, "_guarded_free"):
                ctx._guarded_free()
        super().close(raise_if_closed=raise_if_closed)


def _rebuild_robosuite_env(kwargs):
    return RobosuiteEnv(**kwargs)


class RobosuiteEnv(RobosuiteWrapper):
    """A robosuite task as a TorchRL env, built from names (picklable: ``ParallelEnv`` can spawn it).

    Args:
        task: a robosuite env name (``"Lift"``, ``"PickPlaceCan"``, ... see ``robosuite.ALL_ENVIRONMENTS``) or a
            task variation (``"LiftHigh"``, ``"StackGreenOnRed"``, ``"PickPlaceCanToBreadBin"``,
            ``"PickPlaceMilkToCanBin"``: :data:`~torchrl_skills.envs.experts.tasks.TASK_ENVS`).
        robot: a robosuite robot (``"Panda"``, ``"Sawyer"``, ``"IIWA"``, ``"Jaco"``, ``"Kinova3"``,
            ``"UR5e"``, ...) or a tuple of robots for two-arm tasks.

    Keyword Args:
        cameras: camera names rendered each step; ``()`` = no rendering (a fast state-only env).
        image_size: an int (square) or ``(height, width)``.
        horizon: truncation horizon; default the task registry's (200 for Lift, 400 for PickPlaceCan, ...).
        object_state_layout: ``"slots"`` (default, the task-agnostic 23-d layout) or ``"raw"``.
        state_keys: robosuite obs keys concatenated into ``("observation", "state")``.
        image_keys: camera -> key overrides of the camera -> key rule.
        terminate_on_success: end episodes on success (default False).
        render_quality: ``"fast"`` (default) or ``"default"``.
        hard_reset: robosuite's hard reset (rebuild the sim every reset: 2.2 s instead of 0.14 s). Default False.
        camera_shift: a :class:`~torchrl_skills.envs.shifts.CameraOrbit`.
        color_shift: a :class:`~torchrl_skills.envs.shifts.ColorRandomizer`.
        language_instruction: overrides the registry's instruction.
        task_id: adds an int64 ``"task_id"`` entry of shape (1,).
        seed: seeds resets and shifts.
        device: output device.
        env_kwargs: extra keyword arguments for ``robosuite.make`` (e.g. ``reward_shaping=True``,
            ``controller_configs=...``).

    Raises:
        ValueError: an unknown task, robot or camera (the valid names are listed).
        ImportError: robosuite, or the OpenGL library for rendering, is missing.

    Examples:
        >>> env = RobosuiteEnv("Lift", cameras=("agentview",), image_size=32, seed=0)  # doctest: +SKIP
        >>> td = env.reset()  # doctest: +SKIP
        >>> td["observation", "image"].shape, td["observation", "image"].dtype  # doctest: +SKIP
        (torch.Size([3, 32, 32]), torch.uint8)
        >>> td["observation", "state"].shape, td["language_instruction"]  # doctest: +SKIP
        (torch.Size([9]), 'lift the red cube')
    """

    def __init__(
        self,
        task: str = "Lift",
        robot: str | Sequence[str] = "Panda",
        *,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        image_size: int | tuple[int, int] = 84,
        horizon: int | None = None,
        object_state_layout: str = "slots",
        state_keys: Sequence[str] | None = None,
        image_keys: Mapping[str, Any] | None = None,
        terminate_on_success: bool = False,
        render_quality: str = "fast",
        hard_reset: bool = False,
        camera_shift: CameraOrbit | None = None,
        color_shift: ColorRandomizer | None = None,
        language_instruction: str | None = None,
        task_id: int | None = None,
        seed: int | None = None,
        device: Any = "cpu",
        env_kwargs: Mapping[str, Any] | None = None,
    ):
        init_kwargs = dict(locals())
        for name in ("self", "__class__"):
            init_kwargs.pop(name, None)
        if isinstance(cameras, str):
            cameras = (cameras,)
        cameras = tuple(cameras)
        check_render_quality(render_quality)
        check_object_state_layout(object_state_layout)
        env = self._make_robosuite(task, robot, cameras, image_size, hard_reset, dict(env_kwargs or {}), seed)
        super().__init__(
            env,
            task=task,
            object_state_layout=object_state_layout,
            image_keys=image_keys,
            state_keys=state_keys,
            horizon=horizon,
            terminate_on_success=terminate_on_success,
            render_quality=render_quality,
            camera_shift=camera_shift,
            color_shift=color_shift,
            language_instruction=language_instruction,
            task_id=task_id,
            seed=seed,
            device=device,
        )
        self._init_kwargs = init_kwargs

    def __reduce__(self):
        # rebuilt from the constructor arguments in the receiving process (simulator state is not carried)
        return _rebuild_robosuite_env, (self._init_kwargs,)

    @staticmethod
    def _make_robosuite(task, robot, cameras, image_size, hard_reset, env_kwargs, seed):
        robosuite = _import_robosuite()
        if robosuite_env_name(task) not in robosuite.ALL_ENVIRONMENTS:
            raise ValueError(
                f"unknown robosuite task {task!r}; valid tasks: {sorted(robosuite.ALL_ENVIRONMENTS)} "
                f"and the variations {sorted(TASK_ENVS)}"
            )
        task = robosuite_env_name(task)
        robots = [robot] if isinstance(robot, str) else list(robot)
        bad = [r for r in robots if r not in robosuite.ALL_ROBOTS]
        if bad:
            raise ValueError(f"unknown robosuite robot(s) {bad}; valid robots: {sorted(robosuite.ALL_ROBOTS)}")
        if isinstance(image_size, int):
            height = width = int(image_size)
        else:
            height, width = (int(v) for v in image_size)
        if height <= 0 or width <= 0:
            raise ValueError(f"image_size must be positive, got {image_size!r}")
        if cameras:
            _gl.check_gl_backend()
        kwargs = dict(
            robots=robots[0] if len(robots) == 1 else robots,
            has_renderer=False,
            has_offscreen_renderer=bool(cameras),
            use_camera_obs=bool(cameras),
            camera_names=list(cameras) if cameras else "agentview",
            camera_heights=height,
            camera_widths=width,
            hard_reset=bool(hard_reset),
            ignore_done=True,
            seed=seed,
        )
        kwargs.update(env_kwargs)
        try:
            return robosuite.make(task, **kwargs)
        except ValueError as err:
            if cameras and "is invalid" in str(err):
                valid = RobosuiteEnv._camera_names(robosuite, task, kwargs["robots"])
                bad = [c for c in cameras if c not in valid]
                if bad:
                    raise ValueError(f"unknown camera(s) {bad} for {task} with {robot}; valid cameras: {valid}") from None
            raise

    @staticmethod
    def _camera_names(robosuite, task, robots) -> list[str]:
        import mujoco

        env = robosuite.make(task, robots=robots, has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
        model = env.sim.model._model
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        env.close()
        return names


def robomimic_env_args(meta, tasks) -> dict:
    """robomimic's ``env_args`` of a robosuite dataset written by ``collect-demos``: ``env_name`` is the robosuite
    env class (a variation such as ``LiftHigh`` runs in ``Lift``; its name goes to ``task_variation``), and
    ``env_kwargs`` hold the robots, the default composite controller config, the cameras and image size, so
    ``robosuite.make(env_name, **env_kwargs)`` builds it (registered with
    :func:`torchrl_skills.data.hdf5.register_robomimic_env_args`).

    Raises:
        ValueError: a dataset of several tasks (robomimic's env_args describe one env).
    """
    env = meta.get("env")
    import robosuite

    names = sorted({t["name"].split("/", 1)[-1] for t in tasks.values()})
    if len(names) != 1:
        raise ValueError(f"robomimic's env_args describe one env, but the dataset holds the tasks {names}: export one "
                         "task at a time (export_robomimic(ds.filter(tasks=[name]), ...))")
    robot = env.get("robot") or "Panda"
    cameras = list(env.get("cameras") or [])
    size = int(env.get("image_size") or 84)
    try:
        controller = robosuite.load_composite_controller_config(controller=None, robot=robot)
    except Exception:  # noqa: BLE001 - older robosuite: let robosuite.make pick its default
        controller = None
    kwargs = {"robots": [robot], "has_renderer": False, "has_offscreen_renderer": bool(cameras),
              "use_camera_obs": bool(cameras), "camera_names": cameras or ["agentview"], "camera_heights": size,
              "camera_widths": size, "ignore_done": True, "reward_shaping": False, "control_freq": 20}
    if controller is not None:
        kwargs["controller_configs"] = controller
    out = {"env_name": robosuite_env_name(names[0]), "type": 1, "env_version": robosuite.__version__,
           "env_kwargs": kwargs}
    if out["env_name"] != names[0]:
        out["task_variation"] = names[0]
    return out




register_robomimic_env_args("robosuite", robomimic_env_args)
