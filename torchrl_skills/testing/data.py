"""Small deterministic synthetic demos for tests: episode TensorDicts, datasets, robomimic / LIBERO HDF5 files.

Everything here is seeded and tiny by default, so any test can build data in milliseconds without a simulator.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_skills import keys

__all__ = [
    "make_episode", "make_dataset", "default_lengths", "write_multitask_demos", "write_task_demos",
    "write_robomimic_hdf5", "write_libero_hdf5", "rotate_180", "flip_rows",
]


def default_lengths(num_episodes: int, min_len: int = 5, spread: int = 7) -> list[int]:
    """Deterministic, varied episode lengths: ``min_len + (3 * i) % spread``."""
    return [min_len + (3 * i) % spread for i in range(num_episodes)]


def make_episode(
    T: int,
    *,
    image_keys: Sequence = (keys.IMAGE,),
    image_size: int = 8,
    state_dim: int = 9,
    object_dim: int = 10,
    action_dim: int = 7,
    seed: int = 0,
    success: bool = True,
    next_pixels: bool = False,
    language: str | None = None,
) -> TensorDict:
    """One synthetic episode in the layout collectors hand to :class:`~torchrl_skills.data.DemoWriter`.

    Root: pixels uint8 ``[T, 3, H, W]`` per ``image_keys``, ``keys.STATE`` float32 ``[T, state_dim]``,
    ``keys.OBJECT_STATE`` float32 ``[T, object_dim]`` (omitted when 0), ``keys.ACTION`` float32 in [-1, 1],
    done / terminated / truncated / success bool ``[T, 1]``. ``("next", ...)``: reward float32 ``[T, 1]`` (1 at the
    last step on success), the done flags (done at the last step; terminated on success, truncated otherwise),
    success, and the next state / object state. ``next_pixels=True`` also adds ``("next", pixels)`` (the writer
    drops them). ``language`` adds a ``keys.LANGUAGE`` NonTensorData.

    Examples:
        >>> td = make_episode(4, image_size=8)
        >>> td.batch_size, td[keys.IMAGE].shape, td[keys.IMAGE].dtype, td["next", "done"][:, 0].tolist()
        (torch.Size([4]), torch.Size([4, 3, 8, 8]), torch.uint8, [False, False, False, True])
    """
    if T <= 0:
        raise ValueError(f"T must be positive, got {T}")
    g = torch.Generator().manual_seed(seed)
    pixels = {k: torch.randint(0, 256, (T + 1, 3, image_size, image_size), generator=g, dtype=torch.uint8)
              for k in image_keys}
    state = torch.randn(T + 1, state_dim, generator=g)
    obj = torch.randn(T + 1, object_dim, generator=g)
    action = torch.rand(T, action_dim, generator=g) * 2 - 1
    last = torch.zeros(T, 1, dtype=torch.bool)
    last[-1] = True
    false = torch.zeros(T, 1, dtype=torch.bool)
    succ_next = last.clone() if success else false.clone()
    succ_root = torch.zeros(T, 1, dtype=torch.bool)
    td = TensorDict(
        {
            keys.STATE: state[:-1],
            keys.ACTION: action,
            keys.DONE: false.clone(),
            keys.TERMINATED: false.clone(),
            keys.TRUNCATED: false.clone(),
            keys.SUCCESS: succ_root,
            keys.NEXT: {
                keys.REWARD: succ_next.float(),
                keys.DONE: last.clone(),
                keys.TERMINATED: succ_next.clone(),
                keys.TRUNCATED: last.clone() if not success else false.clone(),
                keys.SUCCESS: succ_next.clone(),
            },
        },
        batch_size=[T],
    )
    td.set((keys.NEXT,) + keys.STATE, state[1:])
    if object_dim:
        td.set(keys.OBJECT_STATE, obj[:-1])
        td.set((keys.NEXT,) + keys.OBJECT_STATE, obj[1:])
    for k, v in pixels.items():
        td.set(k, v[:-1])
        if next_pixels:
            td.set((keys.NEXT,) + (k if isinstance(k, tuple) else (k,)), v[1:])
    if language is not None:
        td.set_non_tensor(keys.LANGUAGE, language)
    return td


def make_dataset(
    root: str | os.PathLike,
    num_episodes: int,
    *,
    num_tasks: int = 1,
    lengths: Sequence[int] | None = None,
    seed: int = 0,
    metadata: Mapping | None = None,
    **episode_kwargs,
):
    """Write ``num_episodes`` synthetic episodes to ``root`` and open the dataset.

    Episode ``i`` has length ``lengths[i]`` (default :func:`default_lengths`), seed ``seed + i`` and task
    ``i % num_tasks``, named ``"task_<k>"`` with language ``"do task <k>"``. ``episode_kwargs`` go to
    :func:`make_episode`.

    Returns:
        the :class:`~torchrl_skills.data.DemoDataset`.
    """
    from torchrl_skills.data import DemoDataset, DemoWriter

    lengths = list(lengths) if lengths is not None else default_lengths(num_episodes)
    if len(lengths) != num_episodes:
        raise ValueError(f"lengths has {len(lengths)} entries for num_episodes={num_episodes}")
    with DemoWriter(root, metadata=dict(metadata or {"env": "synthetic"})) as writer:
        for i, T in enumerate(lengths):
            k = i % num_tasks
            writer.add_episode(make_episode(T, seed=seed + i, **episode_kwargs), task=f"task_{k}",
                               language=f"do task {k}")
    return DemoDataset.open(root)


#: Task names of the skills pipeline's cpu preset (3 pretraining tasks + the held-out one).
PIPELINE_TASKS = ("Stack", "PickPlaceCan", "PickPlaceMilk", "Lift")


def write_multitask_demos(
    root: str | os.PathLike,
    per_task: int = 2,
    tasks: Sequence[str] = PIPELINE_TASKS,
    lengths: Sequence[int] = (9, 13, 11, 7),
):
    """Synthetic demos shaped like the skills pipeline's robosuite demos, so its recipes run in seconds.

    9-d proprio, object state padded to 23 dims, 7-d actions, no pixels; ``per_task`` episodes per task name
    (contiguous), episode ``i`` of length ``lengths[i % len(lengths)]`` and seed ``i``, language ``"do <task>"``.

    Returns:
        ``root``.

    Examples:
        >>> import tempfile
        >>> from torchrl_skills.data import DemoDataset
        >>> root = write_multitask_demos(tempfile.mkdtemp() + "/demos", per_task=1)
        >>> DemoDataset.open(root).num_episodes
        4
    """
    from torchrl_skills.data import DemoWriter

    with DemoWriter(root, metadata={"env": "synthetic"}) as writer:
        i = 0
        for task in tasks:
            for _ in range(per_task):
                writer.add_episode(make_episode(lengths[i % len(lengths)], seed=i, image_keys=(), object_dim=23),
                                   task=task, language=f"do {task}")
                i += 1
    return root


def write_task_demos(
    root: str | os.PathLike, num_tasks: int = 3, per_task: int = 6, *, separable: bool = True, T: int = 20,
    task_prefix: str = "",
):
    """Synthetic demos for task-identification tests: ``per_task`` episodes of length ``T`` per task
    ``"<task_prefix>task_<k>"``; with ``separable`` the proprio is offset by 3·one_hot(k) (a single step tells the
    task), otherwise every task's episodes are drawn alike. The 23-d object state is alike either way.

    Returns:
        the opened :class:`~torchrl_skills.data.DemoDataset`.

    Examples:
        >>> import tempfile
        >>> write_task_demos(tempfile.mkdtemp() + "/d", num_tasks=2, per_task=1, T=4).num_episodes
        2
    """
    from torchrl_skills.data import DemoDataset, DemoWriter

    with DemoWriter(root, metadata={"env": "synthetic"}) as writer:
        i = 0
        for k in range(num_tasks):
            for _ in range(per_task):
                td = make_episode(T, seed=i, image_keys=(), object_dim=23)
                if separable:
                    off = torch.zeros(td.get(keys.STATE).shape[-1])
                    off[k] = 3.0
                    td.set(keys.STATE, 0.3 * td.get(keys.STATE) + off)
                writer.add_episode(td, task=f"{task_prefix}task_{k}", language=f"do task {k}")
                i += 1
    return DemoDataset.open(root)


def flip_rows(img: np.ndarray) -> np.ndarray:
    """Reverse the rows of HWC (or THWC) images: OpenGL's bottom-up frames, as robosuite / LIBERO store them."""
    return np.ascontiguousarray(img[..., ::-1, :, :])


def rotate_180(img: np.ndarray) -> np.ndarray:
    """Rotate HWC (or THWC) images by 180° (torchrl ``LiberoEnv`` / OpenVLA convention)."""
    return np.ascontiguousarray(img[..., ::-1, ::-1, :])


def _demo_names(num_demos: int, demo_names: Sequence[str] | None) -> list[str]:
    names = list(demo_names) if demo_names is not None else [f"demo_{i}" for i in range(num_demos)]
    if len(names) != num_demos:
        raise ValueError(f"demo_names has {len(names)} entries for num_demos={num_demos}")
    return names


def write_robomimic_hdf5(
    path: str | os.PathLike,
    num_demos: int = 3,
    *,
    lengths: Sequence[int] | None = None,
    image_size: int = 84,
    image_names: Sequence[str] = ("agentview_image", "robot0_eye_in_hand_image"),
    object_dim: int = 10,
    state_dim: int = 32,
    seed: int = 0,
    demo_names: Sequence[str] | None = None,
    masks: Mapping[str, Sequence[str]] | None = None,
    env_name: str = "Lift",
    next_obs: bool = True,
) -> dict[str, dict[str, np.ndarray]]:
    """Write a robomimic-layout HDF5 file and return what it holds, per demo.

    Layout (robomimic's ``dataset_states_to_obs``): ``data`` attrs ``total`` and ``env_args`` (JSON);
    ``data/<demo>`` attrs ``num_samples`` and ``model_file``; datasets ``states`` (T, state_dim) float64,
    ``actions`` (T, 7) float64 in [-1, 1], ``rewards`` (T,) float64, ``dones`` (T,) int64 (last = 1),
    ``obs/<image>`` (T, H, W, 3) uint8 HWC, ``obs/robot0_joint_pos`` (T, 7), ``obs/robot0_gripper_qpos`` (T, 2),
    ``obs/robot0_eef_pos`` (T, 3), ``obs/object`` (T, object_dim), and ``next_obs/*`` (obs shifted by one, last
    repeated). ``mask/<key>`` hold demo names as bytes (default ``train`` / ``valid``).

    Returns:
        ``{demo_name: {"actions": ..., "rewards": ..., "dones": ..., "states": ..., "obs/<k>": ..., ...}}``.
    """
    import h5py

    names = _demo_names(num_demos, demo_names)
    lengths = list(lengths) if lengths is not None else default_lengths(num_demos)
    rng = np.random.default_rng(seed)
    truth: dict[str, dict[str, np.ndarray]] = {}
    env_args = {"env_name": env_name, "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        for name, T in zip(names, lengths):
            obs = {n: rng.integers(0, 256, (T + 1, image_size, image_size, 3), dtype=np.uint8) for n in image_names}
            obs["robot0_joint_pos"] = rng.standard_normal((T + 1, 7))
            obs["robot0_gripper_qpos"] = rng.standard_normal((T + 1, 2))
            obs["robot0_eef_pos"] = rng.standard_normal((T + 1, 3))
            if object_dim:
                obs["object"] = rng.standard_normal((T + 1, object_dim))
            ep = {
                "actions": rng.uniform(-1, 1, (T, 7)),
                "states": rng.standard_normal((T, state_dim)),
                "rewards": np.zeros(T),
                "dones": np.zeros(T, dtype=np.int64),
            }
            ep["rewards"][-1] = 1.0
            ep["dones"][-1] = 1
            g = data.create_group(name)
            g.attrs["num_samples"] = T
            g.attrs["model_file"] = "<mujoco model=\"synthetic\"/>"
            for k, v in ep.items():
                g.create_dataset(k, data=v)
            for k, v in obs.items():
                g.create_dataset(f"obs/{k}", data=v[:-1])
                if next_obs:
                    g.create_dataset(f"next_obs/{k}", data=v[1:])
            truth[name] = {**ep, **{f"obs/{k}": v[:-1] for k, v in obs.items()},
                           **{f"next_obs/{k}": v[1:] for k, v in obs.items()}}
        data.attrs["total"] = int(sum(lengths))
        if masks is None and num_demos >= 2:
            masks = {"train": names[:-1], "valid": names[-1:]}
        for key, demos in (masks or {}).items():
            f.create_dataset(f"mask/{key}", data=np.array([d.encode() for d in demos], dtype="S"))
    return truth


def write_libero_hdf5(
    path: str | os.PathLike,
    num_demos: int = 3,
    *,
    lengths: Sequence[int] | None = None,
    image_size: int = 128,
    seed: int = 0,
    demo_names: Sequence[str] | None = None,
    language: str = "put the bowl on the plate",
    problem_name: str = "libero_tabletop_manipulation",
) -> dict[str, dict[str, np.ndarray]]:
    """Write a LIBERO-layout HDF5 file (as LIBERO's ``scripts/create_dataset.py`` does) and return its content.

    ``data`` attrs: ``env_name``, ``problem_info`` (JSON with ``language_instruction``), ``macros_image_convention``
    (``"opengl"``), ``bddl_file_name``, ``bddl_file_content``, ``env_args`` (JSON), ``num_demos``, ``total``.
    ``data/demo_i``: ``actions`` (T, 7) float64, ``states`` (T, 47) float64, ``robot_states`` (T, 9),
    ``rewards`` / ``dones`` uint8 (last = 1), ``obs/agentview_rgb`` and ``obs/eye_in_hand_rgb``
    (T, H, W, 3) uint8 stored **upside down** (rows reversed, OpenGL order), ``obs/joint_states`` (T, 7),
    ``obs/gripper_states`` (T, 2), ``obs/ee_states`` (T, 6), ``obs/ee_pos`` (T, 3), ``obs/ee_ori`` (T, 3).
    No ``next_obs``, no ``mask``.

    Returns:
        ``{demo_name: {...}}`` where ``"upright/agentview_rgb"`` / ``"upright/eye_in_hand_rgb"`` hold the
        images the right way up (what an importer with ``flip_images=True`` must produce, HWC) and the other entries
        hold exactly what is in the file.
    """
    import h5py

    names = _demo_names(num_demos, demo_names)
    lengths = list(lengths) if lengths is not None else default_lengths(num_demos)
    rng = np.random.default_rng(seed)
    truth: dict[str, dict[str, np.ndarray]] = {}
    problem_info = {"problem_name": problem_name, "domain_name": "robosuite", "language_instruction": language}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps(problem_info)
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = f"libero/bddl_files/{Path(path).stem}.bddl"
        data.attrs["bddl_file_content"] = "(define (problem synthetic))"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "problem_name": problem_name, "env_kwargs": {}})
        for name, T in zip(names, lengths):
            upright = {n: rng.integers(0, 256, (T, image_size, image_size, 3), dtype=np.uint8)
                       for n in ("agentview_rgb", "eye_in_hand_rgb")}
            joint = rng.standard_normal((T, 7))
            gripper = rng.standard_normal((T, 2))
            ep = {
                "actions": rng.uniform(-1, 1, (T, 7)),
                "states": rng.standard_normal((T, 47)),
                "robot_states": np.concatenate([gripper, joint], -1),
                "rewards": np.zeros(T, dtype=np.uint8),
                "dones": np.zeros(T, dtype=np.uint8),
                "obs/agentview_rgb": flip_rows(upright["agentview_rgb"]),
                "obs/eye_in_hand_rgb": flip_rows(upright["eye_in_hand_rgb"]),
                "obs/joint_states": joint,
                "obs/gripper_states": gripper,
                "obs/ee_states": rng.standard_normal((T, 6)),
                "obs/ee_pos": rng.standard_normal((T, 3)),
                "obs/ee_ori": rng.standard_normal((T, 3)),
            }
            ep["rewards"][-1] = 1
            ep["dones"][-1] = 1
            g = data.create_group(name)
            g.attrs["num_samples"] = T
            for k, v in ep.items():
                g.create_dataset(k, data=v)
            truth[name] = {**ep, **{f"upright/{k}": v for k, v in upright.items()}}
        data.attrs["num_demos"] = num_demos
        data.attrs["total"] = int(sum(lengths))
    return truth
