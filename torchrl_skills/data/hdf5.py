"""Import robomimic / LIBERO HDF5 demo files into a demo dataset, and export a dataset as robomimic HDF5.

Imports stream the file demo by demo (one demo in memory at a time), sort demos numerically (``demo_10`` after
``demo_9``), check every demo before writing it, and are atomic: the dataset is built in a temporary directory
next to ``root`` and renamed into place only once complete, so a failed import leaves nothing behind.

Image orientation is an explicit option (``flip_images``): robosuite renders with OpenGL's bottom-up rows, so raw
robosuite / LIBERO frames are upside down. ``True`` (= ``"vertical"``) flips the rows, which gives the upright frame
that ``torchrl_skills.envs`` produces; ``"rotate180"`` rotates by 180° (rows and columns), the convention of
torchrl's ``LiberoEnv(flip_image=True)`` and OpenVLA's LIBERO preprocessing.
"""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.data.dataset import DemoDataset
from torchrl_skills.data.writer import DemoWriter

__all__ = [
    "import_robomimic", "import_libero", "export_robomimic", "sorted_demo_names",
    "SIM_STATE", "ROBOMIMIC_IMAGE_KEYS", "ROBOMIMIC_STATE_KEYS", "LIBERO_IMAGE_KEYS", "LIBERO_STATE_KEYS",
    "LIBERO_EXTRA_KEYS",
]

logger = logging.getLogger(__name__)

#: Flattened simulator state of each step (alias of :data:`torchrl_skills.keys.SIM_STATE`).
SIM_STATE = keys.SIM_STATE

#: robomimic obs name → our key.
ROBOMIMIC_IMAGE_KEYS = {"agentview_image": keys.IMAGE, "robot0_eye_in_hand_image": keys.WRIST_IMAGE}
#: robomimic obs names concatenated (in this order) into ``keys.STATE``: 7 joints + 2 gripper qpos.
ROBOMIMIC_STATE_KEYS = ("robot0_joint_pos", "robot0_gripper_qpos")
#: robomimic obs name of the object state, stored as ``keys.OBJECT_STATE``.
ROBOMIMIC_OBJECT_KEY = "object"

#: LIBERO obs name → our key.
LIBERO_IMAGE_KEYS = {"agentview_rgb": keys.IMAGE, "eye_in_hand_rgb": keys.WRIST_IMAGE}
#: LIBERO obs names concatenated into ``keys.STATE``: joint_states (7) + gripper_states (2) = 9 dims.
LIBERO_STATE_KEYS = ("joint_states", "gripper_states")
#: Other LIBERO obs kept as extra observation entries (end-effector pose).
LIBERO_EXTRA_KEYS = {
    "ee_states": (keys.OBSERVATION, "ee_states"),
    "ee_pos": (keys.OBSERVATION, "ee_pos"),
    "ee_ori": (keys.OBSERVATION, "ee_ori"),
}

_FLIPS = {False: None, None: None, True: "vertical", "vertical": "vertical", "rotate180": "rotate180"}
_DEMO_NAME = re.compile(r"^demo_?\d+$")


def _flip_mode(flip_images) -> str | None:
    try:
        return _FLIPS[flip_images]
    except (KeyError, TypeError):
        raise ValueError(f"flip_images must be False, True/'vertical' or 'rotate180', got {flip_images!r}") from None


def _flip(img: np.ndarray, mode: str | None) -> np.ndarray:
    """Flip THWC images: 'vertical' reverses rows, 'rotate180' rows and columns."""
    if mode == "vertical":
        return img[:, ::-1]
    if mode == "rotate180":
        return img[:, ::-1, ::-1]
    return img


def _demo_index(name: str) -> tuple:
    m = re.search(r"(\d+)$", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


def sorted_demo_names(names: Iterable[str]) -> list[str]:
    """Sort demo names by their trailing number: ``demo_2`` before ``demo_10``.

    Examples:
        >>> sorted_demo_names(["demo_10", "demo_9", "demo_1"])
        ['demo_1', 'demo_9', 'demo_10']
    """
    return sorted(names, key=_demo_index)


def _jsonable(v):
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()] if v.dtype.kind in "SO" else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v if isinstance(v, (str, int, float, bool, type(None), list, dict)) else str(v)


def _as_str(x) -> str:
    return x.decode() if isinstance(x, bytes) else str(x)


def _open_h5(path: Path):
    import h5py

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path}: not an HDF5 file; expected a robomimic / LIBERO demo file (.hdf5)")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: cannot be opened as HDF5 ({err}); the file is truncated or corrupt: copy it again "
                         "or regenerate it") from err
    if "data" not in f:
        found = sorted(f.keys())
        f.close()
        raise KeyError(f"{path}: no 'data' group (found: {found}); expected robomimic / LIBERO layout data/demo_N/...")
    return f


def _demo_list(f, path: Path, filter_key: str | None) -> list[str]:
    import h5py

    data = f["data"]
    groups = [k for k in data.keys() if isinstance(data[k], h5py.Group)]
    broken = sorted_demo_names(k for k in groups if _DEMO_NAME.match(k) and "actions" not in data[k])
    if broken:
        raise KeyError(f"{path}: data/{broken[0]} has no 'actions' (found: {sorted(data[broken[0]].keys())})"
                       + (f", nor do {len(broken) - 1} more demo groups ({', '.join(broken[1:4])}"
                          f"{', ...' if len(broken) > 4 else ''})" if len(broken) > 1 else "")
                       + "; every data/demo_N group must hold its actions: repair the file, or delete the group")
    demos = [k for k in groups if "actions" in data[k]]
    not_demos = sorted(set(groups) - set(demos))
    if not_demos:
        logger.warning("%s: skipping %d group(s) under data/ that hold no 'actions' (not demos): %s", path,
                       len(not_demos), not_demos[:5])
    # every mask must name demos that exist, chosen or not, and name each at most once
    if "mask" in f:
        for mk in f["mask"].keys():
            listed = [_as_str(x) for x in f["mask"][mk][()]]
            missing = sorted(set(listed) - set(demos))
            if missing:
                raise KeyError(f"{path}: mask/{mk} lists demos that are not in data/: {missing[:5]}; fix the mask "
                               "(robomimic's filter keys name data/<demo> groups)")
            dups = sorted({x for x in listed if listed.count(x) > 1})
            if dups:
                raise ValueError(f"{path}: mask/{mk} lists demos more than once: {dups[:5]}; each demo may appear "
                                 "once per mask")
    if filter_key is not None:
        masks = f["mask"] if "mask" in f else None
        if masks is None or filter_key not in masks:
            found = sorted(masks.keys()) if masks is not None else []
            raise KeyError(f"{path}: no mask/{filter_key} (found filter keys: {found}); pass filter_key=None or one of them")
        demos = [_as_str(x) for x in masks[filter_key][()]]
    if not demos:
        raise ValueError(f"{path}: data/ holds no demo groups" + (f" in mask/{filter_key}" if filter_key else ""))
    return sorted_demo_names(demos)


def _read(group, name: str, where: str, hint: str):
    if name not in group:
        raise KeyError(f"{where} has no key {name!r} (found: {sorted(group.keys())}); {hint}")
    return group[name][()]


def _check_numeric(arr: np.ndarray, where: str) -> None:
    if np.issubdtype(arr.dtype, np.complexfloating):
        raise TypeError(f"{where} has complex dtype {arr.dtype}; expected a real numeric array")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise TypeError(f"{where} has dtype {arr.dtype}; expected a numeric array")


def _check_finite(arr: np.ndarray, where: str) -> None:
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr)
        if bad.any():
            steps = np.nonzero(bad.reshape(arr.shape[0], -1).any(-1))[0][:10].tolist() if arr.ndim else []
            raise ValueError(f"{where} has {int(bad.sum())} NaN or inf values (steps {steps}); expected finite "
                             "values: drop or repair the demo")


def _check_image(arr: np.ndarray, where: str) -> None:
    if arr.dtype != np.uint8:
        raise TypeError(f"{where} has dtype {arr.dtype}; expected uint8 HWC images")
    if arr.ndim == 4 and arr.shape[-1] == 4:
        raise ValueError(f"{where} has 4 channels (RGBA or RGB-D?); expected (T, H, W, 3) uint8 RGB images: drop "
                         "the 4th channel (arr[..., :3]) before importing, or leave this key out of image_keys")
    if arr.ndim != 4 or arr.shape[-1] not in (1, 3):
        raise ValueError(f"{where} has shape {list(arr.shape)}; expected (T, H, W, 3) uint8 HWC images")


def _camera_problem(ds) -> str | None:
    """Why an obs array that has a per-step shape of 2 or more dims is not a camera we import (uint8, (T, H, W, C)
    with C 1 or 3), or None when it is one."""
    shape, dtype = tuple(ds.shape), ds.dtype
    if len(shape) < 3:
        return None
    if len(shape) == 4 and dtype == np.uint8 and shape[-1] in (1, 3):
        return None
    if len(shape) == 3:
        return (f"shape {list(shape)} (T, H, W: one channel without a channel axis?); expected (T, H, W, 3) or "
                "(T, H, W, 1): add the axis, arr[..., None]")
    if len(shape) == 4 and shape[1] in (1, 3) and shape[-1] not in (1, 3):
        return (f"shape {list(shape)}, which looks channels-first (T, C, H, W); expected channels-last (T, H, W, C): "
                "arr.transpose(0, 2, 3, 1)")
    if len(shape) == 4 and shape[-1] not in (1, 3):
        return (f"{shape[-1]} channels (shape {list(shape)}); expected 1 or 3 (RGB): keep the colour channels, "
                "e.g. arr[..., :3]")
    if dtype != np.uint8:
        return (f"dtype {dtype} (shape {list(shape)}); expected uint8 pixels in [0, 255]: e.g. "
                "(np.clip(arr, 0, 1) * 255).astype(np.uint8) for float images in [0, 1]")
    return f"shape {list(shape)}; expected (T, H, W, C) with C 1 or 3"


def _check_no_lost_cameras(obs, where: str, used: set, skip) -> None:
    """Every obs entry that is neither imported nor explicitly skipped (``skip``: names, or ``"*"`` for every
    camera, as ``image_keys=()`` asks) must be one we would not lose: an image-like array in a layout we do not read
    (float pixels, 2 or 4 channels, channels-first, no channel axis) is an error naming it, never silently dropped.
    A valid camera that ``image_keys`` leaves out is the caller's choice."""
    if skip == "*":
        return
    for name in sorted(obs.keys()):
        if name in used or name in skip:
            continue
        problem = _camera_problem(obs[name])
        if problem is not None:
            raise ValueError(f"{where}/obs/{name} is an image-like array with {problem}. It would be dropped from "
                             f"the import; convert it, or pass skip_cameras=[{name!r}] to import without it")


def _lowdim(arr: np.ndarray, where: str) -> np.ndarray:
    _check_numeric(arr, where)
    _check_finite(arr, where)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{where} has shape {list(arr.shape)}; expected (T, D)")
    return arr


class _Demo:
    """The arrays of one demo, checked; built by the reader, turned into an episode TensorDict."""

    def __init__(self, path: Path, demo: str):
        self.path, self.demo = path, demo
        self.where = f"{path}: data/{demo}"
        self.T: int | None = None
        self.lengths: dict[str, int] = {}

    def length(self, arr: np.ndarray, name: str) -> None:
        n = int(arr.shape[0]) if arr.ndim else 0
        if self.T is None:
            self.T = n
            self.first = name
        elif n != self.T:
            raise ValueError(
                f"{self.where}/{name} has {n} steps but {self.where}/{self.first} has {self.T}; "
                "every array of a demo must have the same length"
            )


def _read_demo(
    f, path: Path, demo: str, *, image_keys: Mapping[str, Any], state_keys: Sequence[str],
    object_key: str | None, extra_keys: Mapping[str, Any] | None, flip: str | None, hint: dict,
    skip_cameras: Sequence[str] = (), success: bool | None = None,
) -> tuple[TensorDict, list]:
    """Read and check one demo; returns the episode TensorDict and the layout of ``keys.STATE``."""
    g = f["data"][demo]
    d = _Demo(path, demo)
    actions = _read(g, "actions", d.where, "expected robomimic / LIBERO layout")
    _check_numeric(actions, f"{d.where}/actions")
    if not np.issubdtype(actions.dtype, np.floating):
        raise TypeError(f"{d.where}/actions has dtype {actions.dtype}; expected floating-point actions")
    if actions.ndim == 1:
        actions = actions[:, None]
    d.length(actions, "actions")
    if d.T == 0:
        raise ValueError(f"{d.where} is empty (actions has 0 steps); remove it or pass filter_key=")
    bad = ~np.isfinite(actions)
    if bad.any():
        steps = np.nonzero(bad.reshape(d.T, -1).any(-1))[0][:10].tolist()
        raise ValueError(f"{d.where}/actions has {int(bad.sum())} NaN or inf values (steps {steps}); "
                         "expected finite actions")
    if "obs" not in g:
        raise KeyError(f"{d.where} has no key 'obs' (found: {sorted(g.keys())}); expected data/<demo>/obs/<key> "
                       "(a raw robomimic demo.hdf5 holds only states: extract observations with robomimic's "
                       "dataset_states_to_obs.py first)")
    obs = g["obs"]
    nxt = g["next_obs"] if "next_obs" in g else None
    T = d.T
    td = TensorDict(batch_size=[T])
    for name, key in image_keys.items():
        arr = _read(obs, name, f"{d.where}/obs", hint["image"])
        _check_image(arr, f"{d.where}/obs/{name}")
        d.length(arr, f"obs/{name}")
        arr = _flip(arr, flip)
        td.set(key, torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2))))

    def lowdim(name: str, what: str):
        arr = _lowdim(_read(obs, name, f"{d.where}/obs", hint[what]), f"{d.where}/obs/{name}")
        d.length(arr, f"obs/{name}")
        if nxt is not None and name in nxt:
            narr = _lowdim(nxt[name][()], f"{d.where}/next_obs/{name}")
            d.length(narr, f"next_obs/{name}")
        else:  # no next_obs (LIBERO): shift by one, the last step repeats the final observation
            narr = np.concatenate([arr[1:], arr[-1:]], 0)
        return torch.from_numpy(arr.astype(np.float32)), torch.from_numpy(narr.astype(np.float32))

    layout = []
    if state_keys:
        parts = [lowdim(name, "state") for name in state_keys]
        layout = [[name, int(p[0].shape[-1])] for name, p in zip(state_keys, parts)]
        td.set(keys.STATE, torch.cat([p[0] for p in parts], -1))
        td.set((keys.NEXT,) + keys.STATE, torch.cat([p[1] for p in parts], -1))
    if object_key is not None:
        cur, new = lowdim(object_key, "object")
        td.set(keys.OBJECT_STATE, cur)
        td.set((keys.NEXT,) + keys.OBJECT_STATE, new)
    used = set(image_keys) | set(state_keys) | ({object_key} if object_key else set())
    if extra_keys is None:  # every other low-dim obs entry under ("observation", name)
        extra_keys = {n: (keys.OBSERVATION, n) for n in obs.keys() if n not in used and obs[n].ndim <= 2
                      and (skip_cameras == "*" or n not in skip_cameras)}
    _check_no_lost_cameras(obs, d.where, used | set(extra_keys), skip_cameras if skip_cameras == "*" else set(skip_cameras))
    for name, key in extra_keys.items():
        cur, new = lowdim(name, "extra")
        key = key if isinstance(key, tuple) else (key,)
        td.set(key, cur)
        td.set((keys.NEXT,) + key, new)
    td.set(keys.ACTION, torch.from_numpy(actions.astype(np.float32)))
    if "states" in g:
        states = _lowdim(g["states"][()], f"{d.where}/states")
        d.length(states, "states")
        td.set(SIM_STATE, torch.from_numpy(states.astype(np.float64)))
    if "rewards" in g:
        rewards = _lowdim(g["rewards"][()], f"{d.where}/rewards")
    elif success is None:
        raise KeyError(f"{d.where} has no 'rewards' (found: {sorted(g.keys())}), so whether the demo succeeded cannot "
                       "be read from the file; pass success=True if these demos are successful (e.g. robomimic's "
                       "human demos) or success=False")
    else:  # the caller says: a successful demo ends with reward 1 at its last step
        rewards = np.zeros((T, 1))
        rewards[-1] = float(success)
    d.length(rewards, "rewards")
    dones = _lowdim(g["dones"][()], f"{d.where}/dones") if "dones" in g else np.zeros((T, 1))
    d.length(dones, "dones")
    rewards = torch.from_numpy(rewards.astype(np.float32))
    terminated = torch.from_numpy(dones.astype(bool))
    last = torch.zeros(T, 1, dtype=torch.bool)
    last[-1] = True
    success = rewards > 0
    false = torch.zeros(T, 1, dtype=torch.bool)
    td.set(keys.DONE, false)
    td.set(keys.TERMINATED, false.clone())
    td.set(keys.TRUNCATED, false.clone())
    td.set(keys.SUCCESS, torch.cat([false[:1], success[:-1]], 0))
    td.set((keys.NEXT, keys.REWARD), rewards)
    td.set((keys.NEXT, keys.DONE), terminated | last)
    td.set((keys.NEXT, keys.TERMINATED), terminated)
    td.set((keys.NEXT, keys.TRUNCATED), last & ~terminated)
    td.set((keys.NEXT, keys.SUCCESS), success)
    return td, layout


def _paths(path) -> list[Path]:
    if isinstance(path, (str, os.PathLike)):
        return [Path(path)]
    paths = [Path(p) for p in path]
    if not paths:
        raise ValueError("no HDF5 file given")
    seen = {}
    for p in paths:
        real = p.resolve()
        if real in seen:
            raise ValueError(f"{p}: given twice (also as {seen[real]}); its demos would be imported twice")
        seen[real] = p
    return paths


def _atomic_import(root: Path, overwrite: bool, build) -> DemoDataset:
    root = Path(root)
    if root.exists() and not overwrite:
        raise ValueError(f"{root}: already exists; pass overwrite=True to replace it or choose another root")
    if root.exists():  # overwrite=True replaces a demo dataset, never a user's file or folder
        if not root.is_dir():
            raise ValueError(f"{root}: is a file, not a demo dataset; overwrite=True only replaces a dataset. "
                             "Choose another root or remove the file yourself")
        if not (root / "metadata.json").is_file() and any(root.iterdir()):
            raise ValueError(f"{root}: holds files but no demo dataset (no metadata.json); overwrite=True only "
                             "replaces a dataset. Choose another root or empty it yourself")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.with_name(f".{root.name}.import-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        build(tmp)
        if root.exists():
            trash = root.with_name(f".{root.name}.old-{os.getpid()}")
            os.replace(root, trash)
            os.replace(tmp, root)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return DemoDataset.open(root)


def _import(
    fmt: str, paths: list[Path], root, *, image_keys, state_keys, object_key, extra_keys, filter_key, flip_images,
    task, language, metadata, overwrite, hint, task_language, skip_cameras=(), success=None,
) -> DemoDataset:
    flip = _flip_mode(flip_images)
    image_keys = dict(image_keys)
    state_keys = tuple(state_keys)

    def build(tmp: Path) -> None:
        from torchrl_skills.utils import progress

        source = {"format": fmt, "files": [str(p) for p in paths], "demos": [], "attrs": []}
        masks: dict[str, list[int]] = {}
        layout = None
        # no `with`: a failed import deletes tmp, so the writer's "resume it" advice would point nowhere
        writer = DemoWriter(tmp, metadata={**dict(metadata or {}), "source": source})
        first = None  # the demo whose layout the dataset takes
        for fi, path in enumerate(paths):
            f = _open_h5(path)
            demo = None
            try:
                attrs = {k: _jsonable(v) for k, v in f["data"].attrs.items() if k != "bddl_file_content"}
                if fmt == "libero" and flip is not None and attrs.get("macros_image_convention") == "opencv":
                    logger.warning("%s: macros_image_convention is 'opencv' (images already upright) but "
                                   "flip_images=%r flips them; pass flip_images=False", path, flip_images)
                source["attrs"].append(attrs)
                file_task, file_language = task_language(path, f)
                demos = _demo_list(f, path, filter_key)
                names_to_ep = {}
                for demo in progress(demos, desc=f"importing {path.name}", disable=True if len(demos) < 50 else None):
                    td, td_layout = _read_demo(f, path, demo, image_keys=image_keys, state_keys=state_keys,
                                               object_key=object_key, extra_keys=extra_keys, flip=flip, hint=hint,
                                               skip_cameras=skip_cameras, success=success)
                    layout = layout or td_layout
                    dattrs = f["data"][demo].attrs
                    t = task if task is not None else (_as_str(dattrs["task"]) if "task" in dattrs else file_task)
                    lang = language if language is not None else (
                        _as_str(dattrs["language"]) if "language" in dattrs else file_language)
                    try:
                        ep = writer.add_episode(td, task=t, language=lang)
                    except (ValueError, TypeError, KeyError) as err:
                        # the writer names its hidden temporary directory: name the user's file and demo, and the
                        # demo the dataset's layout came from (either of the two may be the odd one)
                        msg = str(err.args[0] if err.args else err).replace(f"{tmp}: ", "").replace(str(tmp), str(root))
                        msg = re.sub(r"^episode \d+ ", "", msg)
                        if first is not None and ("differ" in msg or "the dataset stores" in msg):
                            msg += f" (the dataset's layout is that of the first demo imported, {first[0]}: data/{first[1]})"
                        raise type(err)(f"{path}: data/{demo}: {msg}") from err
                    first = first or (path, demo)
                    names_to_ep[demo] = ep
                    source["demos"].append([fi, demo])
                if "mask" in f:
                    for mk in f["mask"].keys():
                        ids = [names_to_ep[_as_str(n)] for n in f["mask"][mk][()] if _as_str(n) in names_to_ep]
                        masks.setdefault(mk, []).extend(ids)
            except OSError as err:  # h5py's raw message for a truncated or corrupt file names neither
                where = f"{path}" + (f": data/{demo}" if demo else "")
                raise ValueError(f"{where}: cannot be read ({err}); the HDF5 file is truncated or corrupt: "
                                 "copy it again or regenerate it") from err
            finally:
                f.close()
        env_args = source["attrs"][0].get("env_args")
        writer.close(extra_metadata={
            "source": source,
            "state_layout": layout,
            "image_keys": {name: list(k) if isinstance(k, tuple) else k for name, k in image_keys.items()},
            "flip_images": flip,
            "masks": {k: sorted(v) for k, v in masks.items()},
            "env_args": json.loads(env_args) if isinstance(env_args, str) else env_args,
        })

    return _atomic_import(Path(root), overwrite, build)


def infer_robomimic_image_keys(path: str | os.PathLike) -> dict:
    """The cameras of a robomimic file: every ``obs`` entry of its first demo that is a uint8 ``[T, H, W, C]``
    array (C 1 or 3), mapped as :data:`ROBOMIMIC_IMAGE_KEYS` does (any other name -> ``("observation", name)``).

    A file that cannot be read this way (not HDF5, no ``data/<demo>/obs``) gives :data:`ROBOMIMIC_IMAGE_KEYS`, so
    that the import itself reports what is wrong with it, naming the file and key.
    """
    import h5py

    try:
        with h5py.File(Path(path), "r") as f:
            data = f.get("data")
            demos = sorted(k for k in data.keys() if "obs" in data[k]) if isinstance(data, h5py.Group) else []
            if not demos:
                return dict(ROBOMIMIC_IMAGE_KEYS)
            obs = data[demos[0]]["obs"]
            names = [n for n in obs if isinstance(obs[n], h5py.Dataset) and obs[n].dtype == np.uint8
                     and obs[n].ndim == 4 and obs[n].shape[-1] in (1, 3)]
    except OSError:
        return dict(ROBOMIMIC_IMAGE_KEYS)
    return {n: ROBOMIMIC_IMAGE_KEYS.get(n, (keys.OBSERVATION, n)) for n in sorted(names)}


def import_robomimic(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    root: str | os.PathLike,
    *,
    image_keys: Mapping[str, Any] | Sequence[str] | None = None,
    state_keys: Sequence[str] | None = None,
    object_key: str | None = ROBOMIMIC_OBJECT_KEY,
    extra_keys: Mapping[str, Any] | Sequence[str] | None = None,
    filter_key: str | None = None,
    flip_images: bool | str = False,
    task: str | None = None,
    language: str | None = None,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    skip_cameras: Sequence[str] = (),
    success: bool | None = None,
) -> DemoDataset:
    """Import robomimic HDF5 file(s) into a demo dataset at ``root``.

    Args:
        path: a robomimic ``.hdf5`` file, or several (one task per file unless ``task`` is given).
        root: the dataset directory to create.

    Keyword Args:
        image_keys: ``{hdf5 obs name: our key}``; a list of names maps the defaults of
            :data:`ROBOMIMIC_IMAGE_KEYS` and any other name to ``("observation", name)``. Defaults to the cameras
            found in the file (:func:`infer_robomimic_image_keys`: ``agentview_image → keys.IMAGE``,
            ``robot0_eye_in_hand_image → keys.WRIST_IMAGE``, others under ``"observation"``; none in a low-dim
            file); ``()`` drops every camera. HWC uint8 images become CHW.
        state_keys: obs names concatenated into ``keys.STATE``. Defaults to :data:`ROBOMIMIC_STATE_KEYS`
            (joint pos 7 + gripper qpos 2).
        object_key: obs name stored as ``keys.OBJECT_STATE`` (None to skip). Defaults to ``"object"``.
        extra_keys: other obs names to keep, ``{name: our key}`` or a list (stored under ``("observation", name)``).
            Defaults to every remaining low-dim obs entry; ``()`` keeps none.
        filter_key: import only the demos listed in ``mask/<filter_key>`` (e.g. ``"train"``).
        flip_images: ``False`` (default: robomimic images are already upright), ``True`` / ``"vertical"`` or
            ``"rotate180"``; see the module docstring.
        task: task name for every demo. Defaults to the demo's ``task`` attribute, else ``env_args["env_name"]``.
        language: instruction. Defaults to the demo's ``language`` attribute, else the task name.
        metadata: extra metadata stored with the dataset.
        overwrite: replace an existing dataset at ``root``.
        skip_cameras: obs names of image-like arrays to leave out. Any other image-like array that is not a
            camera we read (uint8 ``(T, H, W, 1|3)``: not float pixels, 2 or 4 channels, channels-first or without
            a channel axis) is an error naming it rather than being dropped.
        success: for demos without ``rewards``: ``True`` / ``False`` says whether they succeeded (the last step
            then gets reward 1 / 0); ``None`` (default) makes such a demo an error, since its success cannot be read.

    Returns:
        the opened :class:`~torchrl_skills.data.DemoDataset`. ``("next", obs)`` come from ``next_obs`` (low-dim
        entries only; pixels are stored once), ``rewards`` / ``dones`` give reward, terminated
        (``dones``), truncated (last step, not terminated), success (``reward > 0``); ``states`` go to
        :data:`SIM_STATE`. ``metadata["masks"]`` maps each ``mask/<key>`` to episode ids.

    Raises:
        FileNotFoundError / ValueError / KeyError / TypeError: naming the file, demo and key at fault.

    Examples:
        >>> import tempfile
        >>> from torchrl_skills.testing import write_robomimic_hdf5
        >>> d = tempfile.mkdtemp()
        >>> _ = write_robomimic_hdf5(d + "/lift.hdf5", num_demos=2, image_size=8)
        >>> ds = import_robomimic(d + "/lift.hdf5", d + "/lift")
        >>> ds.num_episodes, ds.td[keys.IMAGE].shape[1:], ds.td[keys.STATE].shape[1:], ds.tasks[0]["name"]
        (2, torch.Size([3, 8, 8]), torch.Size([9]), 'Lift')
    """
    no_cameras = image_keys is not None and len(image_keys) == 0  # image_keys=(): every camera dropped, on purpose
    if image_keys is None:
        image_keys = infer_robomimic_image_keys(_paths(path)[0])
    elif not isinstance(image_keys, Mapping):
        image_keys = {n: ROBOMIMIC_IMAGE_KEYS.get(n, (keys.OBSERVATION, n)) for n in image_keys}
    if extra_keys is not None and not isinstance(extra_keys, Mapping):
        extra_keys = {n: (keys.OBSERVATION, n) for n in extra_keys}
    hint = {
        "image": "pass image_keys={name: key} with the camera names of this file, or image_keys=() for low-dim data",
        "state": "pass state_keys=[...] with this file's proprio obs names",
        "object": "pass object_key=<name> or object_key=None",
        "extra": "pass extra_keys=[...] with names this file has",
    }

    def task_language(path, f):
        env_args = f["data"].attrs.get("env_args")
        name = None
        if env_args is not None:
            try:
                name = json.loads(_as_str(env_args)).get("env_name")
            except (json.JSONDecodeError, AttributeError):
                raise ValueError(f"{path}: data attrs 'env_args' is not a JSON object") from None
        name = name or Path(path).stem
        return name, None

    return _import(
        "robomimic", _paths(path), root, image_keys=image_keys,
        state_keys=ROBOMIMIC_STATE_KEYS if state_keys is None else state_keys, object_key=object_key,
        extra_keys=extra_keys, filter_key=filter_key, flip_images=flip_images, task=task, language=language,
        metadata=metadata, overwrite=overwrite, hint=hint, task_language=task_language,
        skip_cameras="*" if no_cameras else tuple(skip_cameras), success=success,
    )


def _libero_language_from_name(path: Path) -> str:
    stem = re.sub(r"_demo$", "", path.stem)
    stem = re.sub(r"^(KITCHEN|LIVING_ROOM|STUDY)_SCENE\d+_", "", stem)
    stem = re.sub(r"^[A-Z_]*SCENE\d+_", "", stem)
    return stem.replace("_", " ")


def import_libero(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    root: str | os.PathLike,
    *,
    image_keys: Mapping[str, Any] | None = None,
    state_keys: Sequence[str] | None = None,
    extra_keys: Mapping[str, Any] | Sequence[str] | None = None,
    flip_images: bool | str = True,
    task: str | None = None,
    language: str | None = None,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    language_from_filename: bool = False,
    skip_cameras: Sequence[str] = (),
) -> DemoDataset:
    """Import LIBERO HDF5 file(s) (``libero_90/<TASK>_demo.hdf5``) into a demo dataset at ``root``.

    Mapping: ``agentview_rgb → keys.IMAGE``, ``eye_in_hand_rgb → keys.WRIST_IMAGE`` (HWC → CHW, flipped per
    ``flip_images``); ``joint_states`` (7) + ``gripper_states`` (2) → ``keys.STATE`` (9 dims);
    ``ee_states`` / ``ee_pos`` / ``ee_ori`` → ``("observation", "ee_states" | "ee_pos" | "ee_ori")``;
    ``states`` → :data:`SIM_STATE`; ``robot_states`` (= gripper + joint states) is not kept. LIBERO files have no
    ``next_obs``: ``("next", obs)`` is the observation shifted by one step, the last step repeating the final one.
    rewards / dones (uint8, last = 1) give reward, terminated and success.

    Args:
        path: a LIBERO ``.hdf5`` file, or several (one task per file).
        root: the dataset directory to create.

    Keyword Args:
        image_keys: ``{hdf5 obs name: our key}``. Defaults to :data:`LIBERO_IMAGE_KEYS`.
        state_keys: obs names concatenated into ``keys.STATE``. Defaults to :data:`LIBERO_STATE_KEYS`.
        extra_keys: other obs to keep. Defaults to :data:`LIBERO_EXTRA_KEYS`; ``()`` keeps none.
        flip_images: LIBERO stores images upside down. ``True`` (default, = ``"vertical"``) flips the rows, as
            ``torchrl_skills.envs`` renders; ``"rotate180"`` matches torchrl's ``LiberoEnv``; ``False`` keeps raw.
        task: task name. Defaults to the file name without ``_demo``.
        language: instruction. Defaults to ``problem_info["language_instruction"]`` (a file without a text there is
            an error, unless ``language_from_filename``).
        metadata: extra metadata stored with the dataset.
        overwrite: replace an existing dataset at ``root``.
        language_from_filename: a file without ``problem_info["language_instruction"]`` gets the file name
            without its ``SCENEn_`` prefix, ``_`` → space (LIBERO's own naming), instead of an error.
        skip_cameras: obs names of image-like arrays to leave out (any other one that is not a camera we read is an
            error naming it, see :func:`import_robomimic`).

    Returns:
        the opened :class:`~torchrl_skills.data.DemoDataset`.

    Examples:
        >>> import tempfile
        >>> from torchrl_skills.testing import write_libero_hdf5
        >>> d = tempfile.mkdtemp()
        >>> _ = write_libero_hdf5(d + "/KITCHEN_SCENE1_open_the_drawer_demo.hdf5", num_demos=2, image_size=8,
        ...                       language="open the drawer")
        >>> ds = import_libero(d + "/KITCHEN_SCENE1_open_the_drawer_demo.hdf5", d + "/libero")
        >>> ds.td[keys.STATE].shape[1:], ds.tasks[0]
        (torch.Size([9]), {'name': 'KITCHEN_SCENE1_open_the_drawer', 'language': 'open the drawer'})
    """
    hint = {
        "image": "pass image_keys={name: key} with the camera names of this file",
        "state": "pass state_keys=[...] with this file's proprio obs names",
        "object": "",
        "extra": "pass extra_keys=() or names this file has",
    }
    if extra_keys is None:
        extra_keys = LIBERO_EXTRA_KEYS
    elif not isinstance(extra_keys, Mapping):
        extra_keys = {n: (keys.OBSERVATION, n) for n in extra_keys}

    def task_language(path: Path, f):
        info = f["data"].attrs.get("problem_info")
        lang = None
        if info is not None:
            try:
                lang = json.loads(_as_str(info)).get("language_instruction")
            except (json.JSONDecodeError, AttributeError):
                raise ValueError(f"{path}: data attrs 'problem_info' is not a JSON object") from None
        name = re.sub(r"_demo$", "", path.stem)
        if isinstance(lang, str) and lang.strip():
            return name, lang.strip()
        if language is not None or language_from_filename:
            return name, _libero_language_from_name(path)  # (an explicit language= wins later)
        found = ("no data attrs 'problem_info'" if info is None else
                 f"problem_info['language_instruction'] is {lang!r}, not a text")
        raise ValueError(f"{path}: {found}, so the task's instruction cannot be read from the file; pass language=... "
                         "or language_from_filename=True (the file name without its SCENEn_ prefix)")

    return _import(
        "libero", _paths(path), root, image_keys=LIBERO_IMAGE_KEYS if image_keys is None else image_keys,
        state_keys=LIBERO_STATE_KEYS if state_keys is None else state_keys, object_key=None,
        extra_keys=extra_keys, filter_key=None, flip_images=flip_images, task=task, language=language,
        metadata=metadata, overwrite=overwrite, hint=hint, task_language=task_language,
        skip_cameras=tuple(skip_cameras),
    )


def export_robomimic(
    dataset_or_root: DemoDataset | str | os.PathLike,
    path: str | os.PathLike,
    *,
    image_keys: Mapping[Any, str] | None = None,
    state_layout: Sequence[tuple[str, int]] | None = None,
    object_key: Any = keys.OBJECT_STATE,
    flip_images: bool | str = False,
    masks: Mapping[str, Sequence[int]] | None = None,
    env_args: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a demo dataset (or a subset) as a robomimic HDF5 file that robomimic's own tools read.

    Layout: ``data`` attrs ``total`` and ``env_args`` (JSON); ``data/demo_<episode id>`` attrs ``num_samples``
    (plus ``task`` / ``language``, which :func:`import_robomimic` reads back); datasets ``actions``, ``rewards``,
    ``dones`` (``("next", "terminated")``), ``states`` (if the dataset has :data:`SIM_STATE`),
    ``obs/<name>`` and ``next_obs/<name>`` (HWC uint8 images; low-dim from ``("next", ...)``; next images are the
    images shifted by one, the last step repeated, since pixels are stored once); ``mask/<key>`` lists demo names.

    Args:
        dataset_or_root: a :class:`~torchrl_skills.data.DemoDataset` (any subset) or a dataset directory.
        path: the ``.hdf5`` file to write (atomically).

    Keyword Args:
        image_keys: ``{our key: robomimic obs name}``. Defaults to the inverse of :data:`ROBOMIMIC_IMAGE_KEYS` (or
            of the mapping the dataset was imported with), for the keys the dataset has.
        state_layout: ``[(name, dim), ...]`` splitting ``keys.STATE``. Defaults to the layout the dataset was
            imported with, else ``robot0_joint_pos`` (7) + ``robot0_gripper_qpos`` (2) for 9-dim states, else one
            ``robot0_proprio`` entry.
        object_key: our key written as ``obs/object`` (None to skip).
        flip_images: orientation change applied to images on the way out (see the module docstring).
        masks: ``{filter key: [episode ids]}``. Defaults to ``metadata["masks"]`` restricted to the exported
            episodes.
        env_args: robomimic env metadata. Defaults to ``metadata["env_args"]``, else built from ``metadata["env"]``.
        overwrite: replace an existing file.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, h5py
        >>> from torchrl_skills.testing import make_dataset
        >>> d = tempfile.mkdtemp()
        >>> ds = make_dataset(d + "/ds", 2, lengths=[3, 4])
        >>> out = export_robomimic(ds, d + "/out.hdf5")
        >>> with h5py.File(out) as f:
        ...     f["data"].attrs["total"], f["data/demo_1/obs/agentview_image"].shape, sorted(f["data/demo_1"].keys())
        (7, (4, 8, 8, 3), ['actions', 'dones', 'next_obs', 'obs', 'rewards'])
    """
    import h5py

    ds = dataset_or_root if isinstance(dataset_or_root, DemoDataset) else DemoDataset.open(dataset_or_root)
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"{path}: already exists; pass overwrite=True to replace it")
    flip = _flip_mode(flip_images)
    meta = ds.metadata
    schema = meta["schema"]

    def has(key) -> bool:
        return (".".join(key) if isinstance(key, tuple) else key) in schema

    if image_keys is None:
        imported = {tuple(v) if isinstance(v, list) else v: k for k, v in (meta.get("image_keys") or {}).items()}
        defaults = {v: k for k, v in ROBOMIMIC_IMAGE_KEYS.items()}
        image_keys = {k: n for k, n in {**defaults, **imported}.items() if has(k)}
    for key in image_keys:
        if not has(key):
            raise KeyError(f"{ds.root}: dataset has no image entry {key!r}; pass image_keys={{key: name}} with one of "
                           f"{sorted(k for k, v in schema.items() if v['dtype'] == 'uint8')}")
    state_dim = schema.get(".".join(keys.STATE), {}).get("shape", [0])[0] if has(keys.STATE) else 0
    if state_layout is None:
        state_layout = meta.get("state_layout")
        if not state_layout:
            state_layout = ([("robot0_joint_pos", 7), ("robot0_gripper_qpos", 2)] if state_dim == 9
                            else [("robot0_proprio", state_dim)] if state_dim else [])
    state_layout = [(str(n), int(d)) for n, d in state_layout]
    if state_dim and sum(d for _, d in state_layout) != state_dim:
        raise ValueError(f"state_layout {state_layout} sums to {sum(d for _, d in state_layout)} dims but "
                         f"{keys.STATE!r} has {state_dim}")
    if object_key is not None and not has(object_key):
        object_key = None
    skip = {keys.STATE, object_key, *image_keys}
    extras = [tuple(k.split(".")) for k, v in schema.items()
              if k.startswith(keys.OBSERVATION + ".") and tuple(k.split(".")) not in skip and v["dtype"] != "uint8"]
    if env_args is None:
        env_args = meta.get("env_args") or robomimic_env_args(meta, ds.tasks)
    if masks is None:
        exported = set(ds.episode_ids)
        masks = {k: [e for e in v if e in exported] for k, v in (meta.get("masks") or {}).items()}
    tasks = ds.tasks
    path.parent.mkdir(parents=True, exist_ok=True)
    # HDF5 on a full disk can crash the process: refuse up front (images go out twice: obs and next_obs)
    from torchrl_skills.data.integrity import check_free_space, leaf_nbytes

    est = sum(leaf_nbytes(spec, ds.num_steps) * (2 if spec["dtype"] == "uint8" else 1) for spec in schema.values())
    check_free_space(path.parent, est, what=f"export {ds.num_episodes} episodes to {path.name}")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_args"] = json.dumps(env_args)
            total = 0
            for ep_id, tid in zip(ds.episode_ids, ds.episode_task_ids):
                ep = ds.episode(ep_id)
                T = ep.batch_size[0]
                total += T
                g = data.create_group(f"demo_{ep_id}")
                g.attrs["num_samples"] = T
                g.attrs["task"] = tasks[tid]["name"]
                g.attrs["language"] = tasks[tid]["language"]
                g.create_dataset("actions", data=ep[keys.ACTION].numpy())
                g.create_dataset("rewards", data=ep[keys.NEXT, keys.REWARD].reshape(T).numpy())
                term = ep.get((keys.NEXT, keys.TERMINATED), default=None)
                if term is None:
                    term = ep[keys.NEXT, keys.DONE]
                g.create_dataset("dones", data=term.reshape(T).numpy().astype(np.int64))
                if has(SIM_STATE):
                    g.create_dataset("states", data=ep[SIM_STATE].numpy())
                for key, name in image_keys.items():
                    img = _flip(ep[key].numpy().transpose(0, 2, 3, 1), flip)
                    img = np.ascontiguousarray(img)
                    g.create_dataset(f"obs/{name}", data=img)
                    g.create_dataset(f"next_obs/{name}", data=np.concatenate([img[1:], img[-1:]], 0))
                low = []
                if state_layout:
                    low += [(name, keys.STATE, sl) for name, sl in _splits(state_layout)]
                if object_key is not None:
                    low.append(("object", object_key, slice(None)))
                low += [(k[-1], k, slice(None)) for k in extras]
                for name, key, sl in low:
                    cur = ep[key][:, sl].numpy()
                    nxt_key = (keys.NEXT,) + (key if isinstance(key, tuple) else (key,))
                    nxt = ep.get(nxt_key, default=None)
                    nxt = nxt[:, sl].numpy() if nxt is not None else np.concatenate([cur[1:], cur[-1:]], 0)
                    g.create_dataset(f"obs/{name}", data=cur)
                    g.create_dataset(f"next_obs/{name}", data=nxt)
            data.attrs["total"] = total
            for mk, ids in masks.items():
                f.create_dataset(f"mask/{mk}", data=np.array([f"demo_{e}".encode() for e in ids], dtype="S"))
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return path


#: suite -> ``fn(metadata, tasks) -> env_args``: how a dataset of that simulator describes its env to robomimic. The
#: simulator layer registers its own (``torchrl_skills.envs`` registers robosuite's on import): data never imports a
#: simulator.
_ENV_ARGS_BUILDERS: dict = {}


def register_robomimic_env_args(suite: str, builder) -> None:
    """Register how the datasets of ``suite`` (``metadata["env"]["suite"]``) describe their env as robomimic
    ``env_args`` (called by the simulator wrappers; see :func:`robomimic_env_args`)."""
    _ENV_ARGS_BUILDERS[suite] = builder


def robomimic_env_args(meta: Mapping[str, Any], tasks: Mapping[int, dict]) -> dict:
    """robomimic's ``env_args`` for a dataset's metadata: what ``create_env_from_metadata`` rebuilds the env from.

    A dataset whose ``metadata["env"]`` names a simulator suite gets that suite's registered builder
    (:func:`register_robomimic_env_args`; robosuite's, in :mod:`torchrl_skills.envs.robosuite`, gives the env class,
    robots, controller and cameras). Other metadata keeps ``metadata["env"]`` as the name.

    Raises:
        ValueError: a simulator dataset whose suite has no registered builder (the message says what to import).
    """
    env = meta.get("env")
    suite = env.get("suite") if isinstance(env, Mapping) else None
    if suite in _ENV_ARGS_BUILDERS:
        return _ENV_ARGS_BUILDERS[suite](meta, tasks)
    if suite is not None:
        raise ValueError(f"the dataset's env is a {suite} env, and no robomimic env_args builder is registered for "
                         f"{suite}: import torchrl_skills.envs (it registers robosuite's) or pass env_args=...")
    name = env if isinstance(env, str) else "unknown"
    return {"env_name": name, "type": 1, "env_kwargs": dict(meta.get("env_kwargs") or {})}
def _splits(layout: Sequence[tuple[str, int]]):
    start = 0
    for name, dim in layout:
        yield name, slice(start, start + dim)
        start += dim
