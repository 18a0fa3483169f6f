"""MetaWorld v3 as TorchRL envs: any task by name, ML10/ML45/MT10/MT50 splits, pixels from any camera.

:class:`MetaWorldWrapper` wraps a live MetaWorld env (a ``metaworld.sawyer_xyz_env.SawyerXYZEnv``);
:class:`MetaWorldEnv` builds one from a task name and a benchmark split, and is what a
:class:`~torchrl.envs.ParallelEnv` should spawn (``functools.partial(MetaWorldEnv, "pick-place-v3", ...)``).
Both follow ``torchrl/envs/libs/libero.py`` and the key schema of :mod:`torchrl_skills.keys`:

* ``("observation", "image")``: the first non-wrist camera, uint8 ``[3, H, W]``, upright (world up = up);
* ``("observation", "wrist_image")``: the wrist camera ``gripperPOV``, same format;
* ``("observation", f"{camera}_image")``: every further camera (or the keys given in ``image_keys``);
* ``("observation", "state")``: robot proprio, float32 ``[4]`` (``[8]`` with the previous frame);
* ``("observation", "object_state")``: object poses + goal, float32 ``[17]`` (``[31]`` with the previous frame);
* ``"language_instruction"``: task text (NonTensor); ``"success"``: bool ``[1]``, MetaWorld's ``info["success"]``;
* ``"task_id"``: int64 ``[1]``, only when ``task_id`` is given;
* ``"reward"``: float32 ``[1]``, MetaWorld's dense (v2) reward, in [0, 10];
* ``"done"`` / ``"terminated"`` / ``"truncated"``: bool ``[1]``; truncated when the horizon is reached.

The 39-d MetaWorld observation is ``[hand xyz (3), gripper opening (1), objects (14), the same 18 for the
previous frame, goal xyz (3)]``. It is split as

* ``state``: ``[0:3]`` hand (end-effector body ``hand``) xyz in metres, ``[3]`` gripper opening in [0, 1]
  (finger distance / 0.1 m). With ``include_previous_frame=True``, ``[4:8]`` are the same 4 of the
  previous step.
* ``object_state``: ``[0:3]`` object 1 xyz, ``[3:7]`` its quaternion (w, x, y, z), ``[7:14]`` object 2
  pos + quat (zeros when the task has one object), then, with ``include_previous_frame=True``, the
  previous step's 14 object dims, and last the goal xyz (3; zeros when ``goal_observable=False``).

So ``state`` + ``object_state`` with ``include_previous_frame=True`` hold exactly MetaWorld's 39 numbers.

Per episode, a new task *variation* (a ``metaworld.Task``: object and goal positions) is drawn, with a
seeded generator, from the 50 variations MetaWorld's own task generator makes for the env name (what
``metaworld.MT1`` / ``metaworld.ML1`` build for one env, with the goal hidden for ML splits).

For scripted experts: :attr:`MetaWorldWrapper.base_env` is the MetaWorld env,
:attr:`MetaWorldWrapper.raw_obs` the last full 39-d observation *with the true goal* (privileged, whatever
``goal_observable`` says), :attr:`MetaWorldWrapper.task` the current ``metaworld.Task`` and
:attr:`MetaWorldWrapper.language_instruction` the task text.

Rendering goes through gymnasium's ``OffScreenViewer``, guarded by :mod:`torchrl_skills.envs._gl` so that
several live envs render correctly, closing one leaves the others intact, and the interpreter exits
without EGL errors. ``render_quality="fast"`` (default) turns MSAA, reflections and shadows off.

Per step, outputs are built from fresh numpy buffers in unchecked TensorDicts on the env's device, and
torchrl's output post-processing is skipped (:class:`~torchrl_skills.envs._common.FastStepMixin`);
``benchmarks/bench_metaworld_env.py`` measures what is left against raw MetaWorld.

Reference:
    Yu et al., "Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement Learning",
    CoRL 2019 (https://arxiv.org/abs/1910.10897); v3 tasks from https://github.com/Farama-Foundation/Metaworld.
    Used by Zhao et al., "What Makes Representation Learning from Videos Hard for Control?" (ML10, 64x64).
"""
from __future__ import annotations

import functools
import importlib.util
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.common import _EnvWrapper

from torchrl_skills import keys
from torchrl_skills.envs._common import (  # noqa: F401 - RENDER_QUALITIES is re-exported
    RENDER_QUALITIES,
    FastStepMixin,
    apply_shift_knobs,
    assign_camera_keys,
    check_render_quality,
    done_spec,
    action_array,
    flag,
    float_scalar,
    step_output,
)

__all__ = [
    "MetaWorldWrapper",
    "MetaWorldEnv",
    "metaworld_task_specs",
    "metaworld_env_names",
    "metaworld_camera_keys",
    "METAWORLD_SPLITS",
    "METAWORLD_CAMERAS",
]

log = logging.getLogger(__name__)

_has_metaworld = importlib.util.find_spec("metaworld") is not None

#: Benchmark splits an env can be taken from (ML splits hide the goal in MetaWorld's own observation).
METAWORLD_SPLITS = ("ML10-train", "ML10-test", "ML45-train", "ML45-test", "MT10", "MT50")
#: Cameras defined in MetaWorld's Sawyer scene.
METAWORLD_CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
#: Task text for every v3 env (MetaWorld ships none; written from each task's description).
_INSTRUCTIONS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the hoop",
    "bin-picking-v3": "pick the puck out of the red bin and place it in the blue bin",
    "box-close-v3": "pick up the lid and place it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "reach around the wall and press the button",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "turn the lock to lock the door",
    "door-open-v3": "open the door",
    "door-unlock-v3": "turn the lock to unlock the door",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "rotate the faucet handle to open it",
    "faucet-close-v3": "rotate the faucet handle to close it",
    "hammer-v3": "pick up the hammer and hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the goal",
    "plate-slide-side-v3": "slide the plate sideways into the goal",
    "plate-slide-back-v3": "slide the plate back out of the goal",
    "plate-slide-back-side-v3": "slide the plate sideways back out of the goal",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grasp the stick and push the box to the goal with it",
    "stick-pull-v3": "grasp the stick and pull the box to the goal with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position over the wall",
    "shelf-place-v3": "pick the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

#: Task-specific top-level bodies of each env's scene (read from the v3 models; the robot, table and
#: retaining wall are left out). :class:`~torchrl_skills.envs.shifts.ColorRandomizer` recolours these by default.
_OBJECTS = {
    "assembly-v3": ("RoundNut", "peg"),
    "basketball-v3": ("bsktball", "basket_goal"),
    "bin-picking-v3": ("obj", "bin_start", "bin_goal"),
    "box-close-v3": ("boxbody", "boxbodytop"),
    "button-press-topdown-v3": ("box",),
    "button-press-topdown-wall-v3": ("box", "wall"),
    "button-press-v3": ("box",),
    "button-press-wall-v3": ("box", "wall"),
    "coffee-button-v3": ("obj", "coffee_machine"),
    "coffee-pull-v3": ("obj", "coffee_machine"),
    "coffee-push-v3": ("obj", "coffee_machine"),
    "dial-turn-v3": ("dial",),
    "disassemble-v3": ("RoundNut", "peg"),
    "door-close-v3": ("door",),
    "door-lock-v3": ("door",),
    "door-open-v3": ("door",),
    "door-unlock-v3": ("door",),
    "hand-insert-v3": ("obj",),
    "drawer-close-v3": ("drawer",),
    "drawer-open-v3": ("drawer",),
    "faucet-open-v3": ("faucetBase",),
    "faucet-close-v3": ("faucetBase",),
    "hammer-v3": ("hammerbody", "box"),
    "handle-press-side-v3": ("box",),
    "handle-press-v3": ("box",),
    "handle-pull-side-v3": ("box",),
    "handle-pull-v3": ("box",),
    "lever-pull-v3": ("lever",),
    "pick-place-wall-v3": ("obj", "wall"),
    "pick-out-of-hole-v3": ("obj",),
    "pick-place-v3": ("obj",),
    "plate-slide-v3": ("puck_channel", "puck_goal"),
    "plate-slide-side-v3": ("puck_channel", "puck_goal"),
    "plate-slide-back-v3": ("puck_channel", "puck_goal"),
    "plate-slide-back-side-v3": ("puck_channel", "puck_goal"),
    "peg-insert-side-v3": ("peg", "box"),
    "peg-unplug-side-v3": ("plug1", "box"),
    "soccer-v3": ("soccer_ball", "goal_whole"),
    "stick-push-v3": ("stick", "object"),
    "stick-pull-v3": ("stick", "object"),
    "push-v3": ("obj",),
    "push-wall-v3": ("obj", "wall"),
    "push-back-v3": ("obj",),
    "reach-v3": ("obj",),
    "reach-wall-v3": ("obj", "wall"),
    "shelf-place-v3": ("obj", "shelf"),
    "sweep-into-v3": ("obj",),
    "sweep-v3": ("obj",),
    "window-open-v3": ("window",),
    "window-close-v3": ("window",),
}

_REGISTRY_PREFIX = "metaworld/"


def _require_metaworld() -> None:
    if not _has_metaworld:
        raise ImportError(
            "metaworld is not installed: pip install metaworld==3.1.1 (it pins mujoco 3.3.0; "
            "gymnasium also needs `packaging`)."
        )
    # MUJOCO_GL must be set before mujoco is imported (headless: egl)
    from torchrl_skills.envs._gl import setup_gl_backend

    setup_gl_backend()


@functools.lru_cache(maxsize=None)
def _split_table() -> dict[str, tuple[str, ...]]:
    _require_metaworld()
    from metaworld import env_dict

    return {
        "ML10-train": tuple(env_dict.ML10_V3["train"]),
        "ML10-test": tuple(env_dict.ML10_V3["test"]),
        "ML45-train": tuple(env_dict.ML45_V3["train"]),
        "ML45-test": tuple(env_dict.ML45_V3["test"]),
        "MT10": tuple(env_dict.MT10_V3),
        "MT50": tuple(env_dict.MT50_V3),
    }


def metaworld_env_names(split: str = "MT50") -> tuple[str, ...]:
    """The v3 env names of a benchmark split, in MetaWorld's order (the ``task_id`` order).

    Args:
        split: one of :data:`METAWORLD_SPLITS`.

    Raises:
        ValueError: unknown split (the message lists the valid ones).

    Examples:
        >>> metaworld_env_names("ML10-test")
        ('drawer-open-v3', 'door-close-v3', 'shelf-place-v3', 'sweep-into-v3', 'lever-pull-v3')
    """
    if split not in METAWORLD_SPLITS:
        raise ValueError(f"MetaWorld split {split!r} is unknown; expected one of {list(METAWORLD_SPLITS)}.")
    return _split_table()[split]


def _check_task(task: str, split: str) -> str:
    if not isinstance(task, str):
        raise TypeError(f"MetaWorld task must be a str such as 'pick-place-v3', got {type(task).__name__}.")
    name = task[len(_REGISTRY_PREFIX):] if task.startswith(_REGISTRY_PREFIX) else task
    names = metaworld_env_names(split)
    if name not in names:
        all_names = _split_table()["MT50"]
        if name in all_names:
            holders = [s for s in METAWORLD_SPLITS if name in _split_table()[s]]
            raise ValueError(
                f"MetaWorld task {name!r} is not in split {split!r} (it is in {holders}); "
                f"tasks of {split!r}: {list(names)}."
            )
        raise ValueError(f"Unknown MetaWorld task {task!r}; valid v3 tasks: {sorted(all_names)}.")
    return name


_VARIATIONS: dict[tuple[str, int], tuple] = {}


def _make_variations(env_name: str, goal_hidden: bool, benchmark_seed: int | None) -> tuple:
    """The 50 ``metaworld.Task`` variations of one env (MetaWorld's own generator, as in MT1 / ML1).

    The object / goal positions depend only on the env and the seed (MetaWorld draws them from the seeded
    global numpy RNG; the ML/MT override only sets ``partially_observable``), so one generator run per
    (env, seed) is cached per process and serves both: the ML tasks are the MT tasks re-encoded with
    ``partially_observable=True``, byte-for-byte what ``metaworld._make_tasks`` gives with the ML override.
    ``benchmark_seed=None`` draws fresh variations every call (not cached).
    """
    _require_metaworld()
    import pickle
    from collections import OrderedDict

    import metaworld
    from metaworld import env_dict

    base = _VARIATIONS.get((env_name, benchmark_seed)) if benchmark_seed is not None else None
    if base is None:
        cls = env_dict.ALL_V3_ENVIRONMENTS[env_name]
        base = tuple(
            metaworld._make_tasks(
                OrderedDict([(env_name, cls)]),
                {env_name: env_dict.ML1_ARGS_KWARGS[env_name]},
                metaworld._MT_OVERRIDE,
                seed=benchmark_seed,
            )
        )
        if benchmark_seed is not None:
            _VARIATIONS[(env_name, benchmark_seed)] = base
    if not goal_hidden:
        return base
    hidden = []
    for task in base:
        data = pickle.loads(task.data)
        data.update(metaworld._ML_OVERRIDE)
        hidden.append(metaworld.Task(env_name=task.env_name, data=pickle.dumps(data)))
    return tuple(hidden)


def metaworld_task_specs() -> list:
    """One :class:`~torchrl_skills.envs.registry.TaskSpec` per MetaWorld v3 env.

    Each spec has ``name="metaworld/<env>"``, ``suite="metaworld"``, the env name, a language instruction,
    the horizon (``max_path_length``, 500), its scene objects (the bodies a colour shift recolours) and
    ``builder="torchrl_skills.envs.metaworld:MetaWorldEnv"``. ``splits`` lists the benchmark splits
    holding the env (of :data:`METAWORLD_SPLITS`), plus the registry's generic ``"train"`` / ``"test"``
    for ML10's train / test classes (the task-mismatch split of Paper B).

    Examples:
        >>> specs = metaworld_task_specs()
        >>> len(specs), specs[0].name, specs[0].horizon
        (50, 'metaworld/assembly-v3', 500)
        >>> [s.splits for s in specs if s.env_name == "drawer-open-v3"]
        [('test', 'ML10-test', 'ML45-train', 'MT10', 'MT50')]
    """
    from torchrl_skills.envs._task_table import TaskSpec

    _require_metaworld()
    from metaworld import env_dict

    table = _split_table()
    specs = []
    for name, cls in env_dict.ALL_V3_ENVIRONMENTS.items():
        generic = ("train",) if name in table["ML10-train"] else ("test",) if name in table["ML10-test"] else ()
        specs.append(
            TaskSpec(
                name=_REGISTRY_PREFIX + name,
                suite="metaworld",
                env_name=name,
                language_instruction=_INSTRUCTIONS[name],
                horizon=int(cls.max_path_length),
                splits=generic + tuple(s for s in METAWORLD_SPLITS if name in table[s]),
                objects=_OBJECTS.get(name, ()),
                builder="torchrl_skills.envs.metaworld:MetaWorldEnv",
            )
        )
    return specs


def _env_name_of(env) -> str | None:
    from metaworld import env_dict

    for name, cls in env_dict.ALL_V3_ENVIRONMENTS.items():
        if type(env) is cls:
            return name
    for name, cls in env_dict.ALL_V3_ENVIRONMENTS.items():
        if isinstance(env, cls):
            return name
    return None


#: MetaWorld's wrist camera (mounted on the gripper), mapped to ``keys.WRIST_IMAGE`` like robosuite's eye-in-hand.
_WRIST_CAMERAS = ("gripperPOV",)


def metaworld_camera_keys(cameras: Sequence[str], image_keys: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Map cameras to TensorDict keys with the same rule as the robosuite env.

    The first camera that is not the wrist camera (``gripperPOV``) -> ``keys.IMAGE``; ``gripperPOV`` ->
    ``keys.WRIST_IMAGE``; any other -> ``("observation", f"{camera}_image")``. ``image_keys`` overrides
    the key of the cameras it names.

    Raises:
        ValueError: ``image_keys`` names a camera that is not rendered, or two cameras share a key.

    Examples:
        >>> metaworld_camera_keys(["corner", "gripperPOV", "topview"])
        {'corner': ('observation', 'image'), 'gripperPOV': ('observation', 'wrist_image'), 'topview': ('observation', 'topview_image')}
        >>> metaworld_camera_keys(["corner2"], image_keys={"corner2": "pixels"})
        {'corner2': 'pixels'}
    """
    return assign_camera_keys(cameras, image_keys, lambda cam: cam in _WRIST_CAMERAS)


def _check_image_size(image_size) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        h = w = int(image_size)
    elif isinstance(image_size, Sequence) and len(image_size) == 2:
        h, w = (int(v) for v in image_size)
    else:
        raise ValueError(f"image_size must be an int or a (height, width) pair, got {image_size!r}.")
    if h < 1 or w < 1:
        raise ValueError(f"image_size must be positive, got {image_size!r}.")
    return h, w


class MetaWorldWrapper(FastStepMixin, _EnvWrapper):
    """A live MetaWorld v3 env as a TorchRL env (pixels, proprio, object state, success, language).

    See the module docstring for the key layout. ``reward`` is MetaWorld's dense reward; ``success`` is
    ``info["success"]``; ``terminated`` is ``success`` when ``terminate_on_success`` else always False;
    ``truncated`` is set once ``horizon`` steps were taken.

    Args:
        env (metaworld.sawyer_xyz_env.SawyerXYZEnv): the env to wrap (any render mode; this wrapper
            renders through its own offscreen viewers).

    Keyword Args:
        tasks (sequence of metaworld.Task, optional): variations to draw one from per episode (seeded).
            Defaults to ``None``: keep the task already set on ``env`` (``env.set_task`` must have run).
        cameras (sequence of str): cameras to render, from :data:`METAWORLD_CAMERAS`. The first non-wrist
            camera goes to ``("observation", "image")``, ``gripperPOV`` to ``("observation", "wrist_image")``,
            others to ``("observation", f"{camera}_image")`` (:func:`metaworld_camera_keys`). ``()`` gives a
            state-only env that never creates a GL context. Defaults to ``("corner",)``.
        image_size (int or (int, int)): frame height and width. Defaults to 64.
        image_keys (mapping, optional): camera name -> output key, overriding the defaults.
        goal_observable (bool): put the goal xyz in ``object_state`` (ML benchmarks hide it). Defaults to True.
        include_previous_frame (bool): append MetaWorld's previous-frame entries to ``state`` and
            ``object_state``. Defaults to False.
        horizon (int, optional): truncation horizon. Defaults to the env's ``max_path_length`` (500).
        terminate_on_success (bool): end the episode (terminated) at the first success. Defaults to False.
        render_quality (str): ``"fast"`` (MSAA, reflections and shadows off) or ``"default"``.
        camera_shift (CameraOrbit, optional): re-sampled and applied after every reset
            (:mod:`torchrl_skills.envs.shifts`).
        color_shift (ColorRandomizer, optional): re-sampled and applied after every reset.
        language_instruction (str, optional): task text. Defaults to the built-in text for the env.
        task_id (int, optional): if given, a ``"task_id"`` int64 ``[1]`` entry with this value.
        seed (int, optional): seeds task draws, shifts and the MetaWorld env.
        device: device of the output tensordicts. Defaults to ``"cpu"``.

    Attributes:
        base_env: the wrapped MetaWorld env.
        raw_obs (np.ndarray): the last 39-d observation with the true goal in ``[-3:]`` (privileged).
        task: the ``metaworld.Task`` of the current episode (``None`` when ``tasks`` was not given).
        language_instruction (str): the task text.

    Examples:
        >>> import metaworld  # doctest: +SKIP
        >>> mt1 = metaworld.MT1("reach-v3", seed=0)  # doctest: +SKIP
        >>> raw = mt1.train_classes["reach-v3"]()  # doctest: +SKIP
        >>> env = MetaWorldWrapper(raw, tasks=mt1.train_tasks, cameras=("corner2",), seed=0)  # doctest: +SKIP
        >>> td = env.reset()  # doctest: +SKIP
        >>> td["observation", "image"].shape, td["observation", "image"].dtype  # doctest: +SKIP
        (torch.Size([3, 64, 64]), torch.uint8)
    """

    git_url = "https://github.com/Farama-Foundation/Metaworld"
    libname = "metaworld"

    @property
    def lib(self):
        import metaworld

        return metaworld

    def __init__(
        self,
        env=None,
        *,
        tasks: Sequence | None = None,
        cameras: Sequence[str] = ("corner",),
        image_size: int | tuple[int, int] = 64,
        image_keys: Mapping[str, Any] | None = None,
        goal_observable: bool = True,
        include_previous_frame: bool = False,
        horizon: int | None = None,
        terminate_on_success: bool = False,
        render_quality: str = "fast",
        camera_shift=None,
        color_shift=None,
        language_instruction: str | None = None,
        task_id: int | None = None,
        seed: int | None = None,
        device="cpu",
        **kwargs,
    ):
        if env is not None:
            kwargs["env"] = env
        if isinstance(cameras, str):
            cameras = (cameras,)
        cameras = tuple(cameras)
        bad = [c for c in cameras if c not in METAWORLD_CAMERAS]
        if bad:
            raise ValueError(f"Unknown MetaWorld camera(s) {bad}; valid cameras: {list(METAWORLD_CAMERAS)}.")
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must not repeat a camera, got {list(cameras)}.")
        check_render_quality(render_quality)
        if horizon is not None and int(horizon) < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon!r}.")
        self.cameras = cameras
        self.image_size = _check_image_size(image_size)
        self.image_keys = metaworld_camera_keys(cameras, image_keys)
        self.goal_observable = bool(goal_observable)
        self.include_previous_frame = bool(include_previous_frame)
        self.horizon = None if horizon is None else int(horizon)
        self.terminate_on_success = bool(terminate_on_success)
        self.render_quality = render_quality
        self.camera_shift = camera_shift
        self.color_shift = color_shift
        self.language_instruction = language_instruction
        self.task_id = None if task_id is None else int(task_id)
        self._tasks = None if tasks is None else tuple(tasks)
        self.task = None
        self.raw_obs: np.ndarray | None = None
        self._viewer = None
        self._upside_down: dict[str, bool] = {}
        self._elapsed = 0
        self._init_seed = seed
        self._reseed(seed)
        super().__init__(device=device, **kwargs)

    # ------------------------------------------------------------------ construction
    def _check_kwargs(self, kwargs: dict):
        if "env" not in kwargs:
            raise TypeError("MetaWorldWrapper needs a MetaWorld env: MetaWorldWrapper(env, ...).")
        _require_metaworld()
        from metaworld.sawyer_xyz_env import SawyerXYZEnv

        if not isinstance(kwargs["env"], SawyerXYZEnv):
            raise TypeError(
                f"MetaWorldWrapper wraps a metaworld SawyerXYZEnv, got {type(kwargs['env']).__name__}; "
                "unwrap gymnasium wrappers first (env.unwrapped) or use MetaWorldEnv(task_name)."
            )

    def _build_env(self, env):
        name = _env_name_of(env)
        self.env_name = name
        if self._tasks is not None:
            if len(self._tasks) == 0:
                raise ValueError("tasks is empty; pass the metaworld.Task variations of the env, or None.")
            wrong = {t.env_name for t in self._tasks if t.env_name != name}
            if wrong:
                raise ValueError(f"tasks hold variations of {sorted(wrong)}, but the env is {name!r}.")
        elif not env._set_task_called:
            raise ValueError(
                f"the {type(env).__name__} env has no task set: call env.set_task(task) first or pass tasks=..."
            )
        if self.language_instruction is None:
            self.language_instruction = _INSTRUCTIONS.get(name, name or type(env).__name__)
        if self.horizon is None:
            self.horizon = int(env.max_path_length)
        # metaworld raises once curr_path_length reaches max_path_length: let the wrapper's horizon rule
        env.max_path_length = self.horizon
        return env

    def _make_specs(self, env) -> None:
        import mujoco

        if self._tasks is not None:
            env.set_task(self._tasks[0])
        obs, _ = env.reset()
        raw = self._fill_goal(obs)
        state, obj = self._split_obs(raw)
        if self.cameras:
            self._make_viewer(env)
            for cam in self.cameras:
                cid = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
                # camera y axis = image up; MetaWorld's corner cameras have it pointing down (upside down)
                self._upside_down[cam] = bool(env.data.cam_xmat[cid].reshape(3, 3)[2, 1] < 0)
        self._cam_ids = {
            cam: mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, cam) for cam in self.cameras
        }
        h, w = self.image_size
        obs_spec = Composite(shape=(), device=self.device)
        obs_spec[keys.STATE] = Unbounded(shape=state.shape, dtype=torch.float32, device=self.device)
        obs_spec[keys.OBJECT_STATE] = Unbounded(shape=obj.shape, dtype=torch.float32, device=self.device)
        for cam in self.cameras:
            obs_spec[self.image_keys[cam]] = Unbounded(shape=(3, h, w), dtype=torch.uint8, device=self.device)
        obs_spec[keys.LANGUAGE] = NonTensor(shape=(), example_data=self.language_instruction, device=self.device)
        obs_spec[keys.SUCCESS] = Categorical(2, dtype=torch.bool, shape=(1,), device=self.device)
        if self.task_id is not None:
            obs_spec[keys.TASK_ID] = Unbounded(shape=(1,), dtype=torch.int64, device=self.device)
        self.observation_spec = obs_spec
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(4,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = done_spec(self.device)

    def _make_viewer(self, env) -> None:
        import mujoco
        from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

        from torchrl_skills.envs._gl import check_gl_backend, guard_gymnasium_viewer

        check_gl_backend()
        h, w = self.image_size
        model = env.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, w)
        model.vis.global_.offheight = max(model.vis.global_.offheight, h)
        fast = self.render_quality == "fast"
        if fast:
            # read when the MjrContext is made: no MSAA buffers, and no 4096^2 shadow map allocated
            # (shadows are off below anyway; saves ~65 MB per env, the frame is bit-identical)
            model.vis.quality.offsamples = 0
            model.vis.quality.shadowsize = 0
        viewer = OffScreenViewer(model, env.data, w, h)
        viewer = guard_gymnasium_viewer(viewer, fast=fast)
        if fast:
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._viewer = viewer

    def _init_env(self) -> None:
        if self._init_seed is not None:
            self.set_seed(self._init_seed)

    # ------------------------------------------------------------------ properties
    @property
    def base_env(self):
        """The wrapped MetaWorld env (``SawyerXYZEnv``)."""
        return self._env

    @property
    def tasks(self) -> tuple | None:
        """The task variations drawn from at reset (``None``: the env keeps its own task)."""
        return self._tasks

    # ------------------------------------------------------------------ seeding
    def _reseed(self, seed: int | None) -> None:
        task_ss, cam_ss, color_ss = np.random.SeedSequence(seed).spawn(3)
        self._task_rng = np.random.default_rng(task_ss)
        self._camera_rng = np.random.default_rng(cam_ss)
        self._color_rng = np.random.default_rng(color_ss)

    def _set_seed(self, seed: int | None) -> None:
        self._reseed(seed)
        if seed is not None:
            self._env.seed(int(seed) % 2**32)

    # ------------------------------------------------------------------ obs helpers
    def _fill_goal(self, obs: np.ndarray) -> np.ndarray:
        raw = np.array(obs, dtype=np.float64)
        raw[-3:] = self._env._get_pos_goal()
        self.__dict__["raw_obs"] = raw  # past nn.Module.__setattr__: this runs every step
        return raw

    def _split_obs(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # slices written into float32 arrays in place (the float64 -> float32 rounding of concatenate + astype)
        if self.include_previous_frame:
            state = np.empty(8, dtype=np.float32)
            state[0:4], state[4:8] = raw[0:4], raw[18:22]
            obj = np.empty(31, dtype=np.float32)
            obj[0:14], obj[14:28] = raw[4:18], raw[22:36]
        else:
            state = raw[0:4].astype(np.float32)
            obj = np.empty(17, dtype=np.float32)
            obj[0:14] = raw[4:18]
        if self.goal_observable:
            obj[-3:] = raw[36:39]
        else:
            obj[-3:] = 0.0
        return state, obj

    def _render(self, cam: str) -> torch.Tensor:
        # OffScreenViewer flips MuJoCo's bottom-up rows; rotate upside-down cameras by 180 degrees
        img = self._viewer.render("rgb_array", camera_id=self._cam_ids[cam])
        if self._upside_down[cam]:
            img = img[::-1, ::-1]
        return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))

    def render_camera(self, camera: str) -> np.ndarray:
        """Render one of this env's cameras now, as uint8 ``[H, W, 3]`` (upright), e.g. for videos."""
        if camera not in self._cam_ids:
            raise ValueError(f"camera {camera!r} is not rendered by this env; cameras={list(self.cameras)}.")
        return self._render(camera).permute(1, 2, 0).numpy()

    def _read_obs(self, raw: np.ndarray, success: bool, extra: dict | None = None) -> TensorDict:
        # unchecked TensorDicts (step_output): this runs every step, next to a ~1 ms physics step.
        # extra: the step's reward and flags; None for a reset (flags all False)
        state, obj = self._split_obs(raw)
        observation = {keys.STATE[1]: torch.from_numpy(state), keys.OBJECT_STATE[1]: torch.from_numpy(obj)}
        root = {keys.SUCCESS: flag(success)}
        others = []
        for cam in self.cameras:
            key, image = self.image_keys[cam], self._render(cam)
            if isinstance(key, tuple) and len(key) == 2 and key[0] == keys.OBSERVATION:
                observation[key[1]] = image
            else:
                others.append((key, image))
        if self.task_id is not None:
            root[keys.TASK_ID] = torch.from_numpy(np.array([self.task_id], dtype=np.int64))
        if extra is not None:
            root.update(extra)
        root[keys.OBSERVATION] = None  # placeholder (step_output): the key order of the landed outputs
        root[keys.LANGUAGE] = self._language_data()
        if extra is None:  # a reset
            root[keys.DONE], root[keys.TERMINATED], root[keys.TRUNCATED] = flag(False), flag(False), flag(False)
        return step_output(observation, root, others, self.device)

    def _apply_shifts(self) -> None:
        if self.camera_shift is None and self.color_shift is None:
            return
        import mujoco

        # the knobs restore the model's original values before drawing new ones (envs/shifts.py)
        model, data = self._env.model, self._env.data
        apply_shift_knobs(self.camera_shift, self.color_shift, model, data, self._camera_rng, self._color_rng)
        mujoco.mj_forward(model, data)

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self.__dict__.get("is_closed", False):
            raise RuntimeError(f"{type(self).__name__}({getattr(self, 'task', None) or getattr(self, 'env_name', '')!r}) is "
                               "closed; build a new env to reset it")
        if self._tasks is not None:
            self.task = self._tasks[int(self._task_rng.integers(len(self._tasks)))]
            self._env.set_task(self.task)
        obs, _ = self._env.reset()
        self._apply_shifts()
        self._elapsed = 0
        return self._read_obs(self._fill_goal(obs), success=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # np.clip's values (NaN kept), with two ufunc calls instead of np.clip's Python dispatch
        action = np.minimum(np.maximum(action_array(tensordict.get(keys.ACTION)), -1.0), 1.0)
        obs, reward, _, _, info = self._env.step(action)
        attrs = self.__dict__  # past nn.Module.__setattr__
        attrs["_elapsed"] = elapsed = attrs["_elapsed"] + 1
        success = bool(info["success"])
        terminated = success and self.terminate_on_success
        truncated = elapsed >= self.horizon and not terminated
        extra = {
            keys.REWARD: float_scalar(reward),
            keys.TERMINATED: flag(terminated),
            keys.TRUNCATED: flag(truncated),
            keys.DONE: flag(terminated or truncated),
        }
        return self._read_obs(self._fill_goal(obs), success=success, extra=extra)

    # ------------------------------------------------------------------ lifetime
    def close(self, *, raise_if_closed: bool = True) -> None:
        """Free this env's render context (other live envs keep rendering) and close MetaWorld's env."""
        viewer = self.__dict__.get("_viewer")
        if viewer is not None:
            viewer.close()
            self._viewer = None
        super().close(raise_if_closed=raise_if_closed)


class MetaWorldEnv(MetaWorldWrapper):
    """A MetaWorld v3 task by name, with a new task variation per episode drawn from its benchmark split.

    Picklable through its constructor arguments: give :class:`~torchrl.envs.ParallelEnv` a
    ``functools.partial(MetaWorldEnv, "pick-place-v3", seed=...)``.

    Args:
        task (str): a v3 env name (``"pick-place-v3"``) or its registry name (``"metaworld/pick-place-v3"``).

    Keyword Args:
        split (str): the benchmark split the task is taken from, one of :data:`METAWORLD_SPLITS`. ML splits
            make MetaWorld hide the goal in its own observation (as the ML benchmarks do); the output follows
            ``goal_observable`` either way. Defaults to ``"MT50"`` (all 50 tasks).
        benchmark_seed (int, optional): seed of MetaWorld's variation generator (50 variations per env).
            Defaults to 0.
        cameras, image_size, image_keys, goal_observable, include_previous_frame, horizon,
        terminate_on_success, render_quality, camera_shift, color_shift, language_instruction, task_id,
        seed, device: see :class:`MetaWorldWrapper`.

    Raises:
        ValueError: unknown task, split or camera (the message lists the valid names).

    Examples:
        >>> from torchrl_skills.envs.metaworld import MetaWorldEnv
        >>> env = MetaWorldEnv("pick-place-v3", cameras=("corner", "gripperPOV"), seed=0)  # doctest: +SKIP
        >>> td = env.reset()  # doctest: +SKIP
        >>> td["observation", "image"].shape, td["observation", "wrist_image"].shape  # doctest: +SKIP
        (torch.Size([3, 64, 64]), torch.Size([3, 64, 64]))
        >>> td["observation", "state"].shape, td["observation", "object_state"].shape  # doctest: +SKIP
        (torch.Size([4]), torch.Size([17]))
        >>> td["language_instruction"]  # doctest: +SKIP
        'pick the puck and place it at the goal'
        >>> env.rollout(3)["next", "success"].shape  # doctest: +SKIP
        torch.Size([3, 1])
    """

    def __init__(
        self,
        task: str = "pick-place-v3",
        *,
        split: str = "MT50",
        benchmark_seed: int | None = 0,
        **kwargs,
    ):
        # the other keyword arguments (cameras ... device) are MetaWorldWrapper's, with its defaults
        _require_metaworld()
        name = _check_task(task, split)
        self.split = split
        self.benchmark_seed = benchmark_seed
        tasks = _make_variations(name, split.startswith("ML"), benchmark_seed)
        super().__init__(task=name, tasks=tasks, **kwargs)

    def _check_kwargs(self, kwargs: dict):
        if "task" not in kwargs:
            raise TypeError("MetaWorldEnv needs a task name, e.g. MetaWorldEnv('pick-place-v3').")

    def _build_env(self, task: str):
        from metaworld import env_dict

        env = env_dict.ALL_V3_ENVIRONMENTS[task]()
        return super()._build_env(env)
