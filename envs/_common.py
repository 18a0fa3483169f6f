"""Pieces shared by the MetaWorld and robosuite wrappers: camera -> key rule, done specs, shift knobs,
the task-agnostic object-state slot layout.

Internal: the public entry points are :func:`torchrl_skills.envs.robosuite.camera_keys` and
:func:`torchrl_skills.envs.metaworld.metaworld_camera_keys`, which differ only in what a wrist camera is.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torchrl.data import Categorical, Composite

from torchrl_skills import keys

__all__ = [
    "RENDER_QUALITIES",
    "OBJECT_STATE_LAYOUTS",
    "OBJECT_STATE_SLOTS",
    "OBJECT_STATE_DIM",
    "apply_shift_knobs",
    "assign_camera_keys",
    "check_object_state_layout",
    "check_render_quality",
    "done_spec",
]

#: ``render_quality`` values of both wrappers: ``"fast"`` (MSAA and reflections off) or ``"default"``.
RENDER_QUALITIES = ("fast", "default")

#: ``object_state_layout`` values: ``"slots"`` (the task-agnostic layout of :data:`OBJECT_STATE_SLOTS`) or
#: ``"raw"`` (the simulator's own object-state vector, whose entries differ per task).
OBJECT_STATE_LAYOUTS = ("slots", "raw")

#: The ``"slots"`` layout of ``("observation", "object_state")``: slot name -> slice of the 23-d vector.
#: Every slot means the same thing in every task (positions in the world frame, m; quaternions xyzw):
#: the object to manipulate (pose, and its offset from the gripper), the place target (and its offset
#: from the object), and an optional second object (zeros when the task has none).
OBJECT_STATE_SLOTS: dict[str, slice] = {
    "object_pos": slice(0, 3),
    "object_quat": slice(3, 7),
    "object_to_eef": slice(7, 10),  # object pos - eef pos
    "target_pos": slice(10, 13),
    "target_to_object": slice(13, 16),  # target pos - object pos
    "second_pos": slice(16, 19),
    "second_quat": slice(19, 23),
}
#: Size of the ``"slots"`` object state.
OBJECT_STATE_DIM = 23


def check_object_state_layout(layout: str) -> str:
    """Return ``layout`` if it is one of :data:`OBJECT_STATE_LAYOUTS`.

    Raises:
        ValueError: any other value (the valid ones are listed).

    Examples:
        >>> check_object_state_layout("slots")
        'slots'
        >>> OBJECT_STATE_SLOTS["target_pos"]
        slice(10, 13, None)
    """
    if layout not in OBJECT_STATE_LAYOUTS:
        raise ValueError(f"object_state_layout must be one of {list(OBJECT_STATE_LAYOUTS)}, got {layout!r}.")
    return layout


def check_render_quality(render_quality: str) -> str:
    """Return ``render_quality`` if it is one of :data:`RENDER_QUALITIES`.

    Raises:
        ValueError: any other value (the valid ones are listed).

    Examples:
        >>> check_render_quality("fast")
        'fast'
    """
    if render_quality not in RENDER_QUALITIES:
        raise ValueError(f"render_quality must be one of {list(RENDER_QUALITIES)}, got {render_quality!r}.")
    return render_quality


def assign_camera_keys(
    cameras: Sequence[str], image_keys: Mapping[str, Any] | None, is_wrist: Callable[[str], bool]
) -> dict[str, Any]:
    """Map cameras to TensorDict keys: first non-wrist -> ``keys.IMAGE``, first wrist -> ``keys.WRIST_IMAGE``.

    Any other camera goes to ``("observation", f"{camera}_image")``; ``image_keys`` overrides the key of the
    cameras it names.

    Raises:
        ValueError: ``image_keys`` names a camera that is not in ``cameras``, or two cameras share a key.

    Examples:
        >>> assign_camera_keys(["a", "hand", "b"], None, lambda cam: cam == "hand")
        {'a': ('observation', 'image'), 'hand': ('observation', 'wrist_image'), 'b': ('observation', 'b_image')}
    """
    image_keys = dict(image_keys or {})
    unknown = sorted(set(image_keys) - set(cameras))
    if unknown:
        raise ValueError(f"image_keys names camera(s) {unknown} that are not rendered; cameras: {list(cameras)}")
    out: dict[str, Any] = {}
    main = wrist = False
    for cam in cameras:
        cam_is_wrist = is_wrist(cam)
        if cam_is_wrist and not wrist:
            key, wrist = keys.WRIST_IMAGE, True
        elif not cam_is_wrist and not main:
            key, main = keys.IMAGE, True
        else:
            key = (keys.OBSERVATION, f"{cam}_image")
        out[cam] = image_keys.get(cam, key)
    if len(set(out.values())) != len(out):
        raise ValueError(f"image_keys map two cameras to the same key: {out}; pass distinct image_keys")
    return out


def done_spec(device) -> Composite:
    """The ``done`` / ``terminated`` / ``truncated`` bool ``[1]`` spec of both wrappers.

    Examples:
        >>> sorted(done_spec("cpu").keys())
        ['done', 'terminated', 'truncated']
    """
    flag = lambda: Categorical(2, dtype=torch.bool, shape=(1,), device=device)  # noqa: E731
    return Composite(
        {keys.DONE: flag(), keys.TERMINATED: flag(), keys.TRUNCATED: flag()}, shape=(), device=device
    )


def apply_shift_knobs(
    camera_shift, color_shift, model, data, camera_rng: np.random.Generator, color_rng: np.random.Generator
) -> dict[str, Any]:
    """Re-draw and apply the camera / color shift knobs on a raw ``mujoco.MjModel`` / ``MjData`` (in place).

    Each knob restores the model's original values before drawing new ones (:mod:`torchrl_skills.envs.shifts`).

    Returns:
        what was drawn: ``camera_yaw`` / ``camera_pitch`` (degrees) and ``colors``, for the knobs that are set
        (empty when both are ``None``).
    """
    params: dict[str, Any] = {}
    if camera_shift is not None:
        params["camera_yaw"], params["camera_pitch"] = camera_shift.apply(model, data, camera_rng)
    if color_shift is not None:
        params["colors"] = color_shift.apply(model, color_rng)
    return params
