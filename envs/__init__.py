"""Simulator layer: robosuite, MetaWorld and LIBERO as TorchRL envs, shift knobs, transforms, task registry.

Installed as ``torchrl_skills.envs``. Importing this package does not import a simulator (each wrapper
imports its simulator when it is built), but it selects a headless OpenGL backend (``MUJOCO_GL=egl``
when there is no display and the user set nothing) before robosuite can read it.
"""
from torchrl_skills.envs._gl import setup_gl_backend as _setup_gl_backend

_setup_gl_backend()

from torchrl_skills.envs.registry import TASKS, TaskSpec, get_task, list_tasks, make_env, register_task, task_index  # noqa: E402
from torchrl_skills.envs.robosuite import RobosuiteEnv, RobosuiteWrapper, camera_keys  # noqa: E402
from torchrl_skills.envs.shifts import ActionNoise, CameraOrbit, ColorRandomizer, NoisyPolicy, orbit_camera  # noqa: E402
from torchrl_skills.envs.transforms import make_transforms  # noqa: E402
from torchrl_skills.envs.metaworld import (  # noqa: E402
    MetaWorldEnv,
    MetaWorldWrapper,
    metaworld_camera_keys,
    metaworld_env_names,
    metaworld_task_specs,
)
from torchrl_skills.envs.collect import collect_dataset, collect_episodes, rollout_episode  # noqa: E402
from torchrl_skills.envs.experts import ExpertVariation, make_expert, supported_tasks  # noqa: E402
from torchrl_skills.envs.libero import (  # noqa: E402  (LIBERO itself is imported when an env is built)
    LiberoEnv,
    libero_available,
    libero_protocol_episodes,
    libero_task_names,
    make_libero_env,
)

__all__ = [
    "RobosuiteEnv",
    "RobosuiteWrapper",
    "camera_keys",
    "TaskSpec",
    "TASKS",
    "get_task",
    "list_tasks",
    "make_env",
    "register_task",
    "task_index",
    "orbit_camera",
    "CameraOrbit",
    "ColorRandomizer",
    "ActionNoise",
    "NoisyPolicy",
    "make_transforms",
    # other helpers add their exports below this line
    "MetaWorldEnv",
    "MetaWorldWrapper",
    "metaworld_camera_keys",
    "metaworld_env_names",
    "metaworld_task_specs",
    "make_expert",
    "supported_tasks",
    "ExpertVariation",
    "collect_episodes",
    "collect_dataset",
    "rollout_episode",
    "LiberoEnv",
    "make_libero_env",
    "libero_available",
    "libero_protocol_episodes",
    "libero_task_names",
]
