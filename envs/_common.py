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
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite

from torchrl_skills import keys

__all__ = [
    "EMPTY_SIZE",
    "FastStepMixin",
    "action_array",
    "RENDER_QUALITIES",
    "OBJECT_STATE_LAYOUTS",
    "OBJECT_STATE_SLOTS",
    "OBJECT_STATE_DIM",
    "apply_shift_knobs",
    "assign_camera_keys",
    "check_object_state_layout",
    "check_render_quality",
    "done_spec",
    "flag",
    "float_scalar",
    "output_device",
    "step_output",
]

#: ``torch.Size([])``, the batch size of every output of both wrappers (built once).
EMPTY_SIZE = torch.Size([])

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


def flag(value: bool) -> torch.Tensor:
    """A fresh bool tensor of shape ``(1,)`` (``from_numpy``: about 3x cheaper than ``torch.tensor([value])``).

    Examples:
        >>> flag(True)
        tensor([True])
    """
    return torch.from_numpy(np.array([bool(value)]))


def float_scalar(value: float) -> torch.Tensor:
    """A fresh float32 tensor of shape ``(1,)``, the value rounded as ``torch.tensor([value], dtype=torch.float32)``.

    Examples:
        >>> float_scalar(0.5)
        tensor([0.5000])
    """
    return torch.from_numpy(np.array([value], dtype=np.float32))


def output_device(device) -> torch.device | None:
    """The device to build output TensorDicts on directly: ``device`` when it is the CPU, else ``None``.

    Outputs carry the env's device, as torchrl's own wrappers do; without it
    :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset` (hence ``rollout``) casts every step's tensordict
    to the env's device. Non-CPU outputs are built on the CPU and moved once (see :func:`step_output`).
    """
    if device is None:
        return None
    if not isinstance(device, torch.device):
        device = torch.device(device)
    return device if device.type == "cpu" else None


def action_array(action: torch.Tensor) -> np.ndarray:
    """The numpy view of an action tensor (detached and moved to the CPU only when it needs it).

    One ``.numpy()`` call in the common case (a CPU tensor without grad) instead of three torch calls (about 1 us
    less warm; no change of the step overhead measurable in ``benchmarks/bench_metaworld_env.py``). ``.numpy()``
    refuses a tensor that requires grad (RuntimeError) or lives on another device (TypeError); those are detached /
    moved, and anything else (e.g. an unsupported dtype) raises as ``.numpy()`` does.
    """
    try:
        return action.numpy()
    except (RuntimeError, TypeError):
        pass
    if action.requires_grad:
        action = action.detach()
    if action.device.type != "cpu":
        action = action.cpu()
    return action.numpy()


_TD_ATTRS = ("_device", "_tensordict", "_batch_size", "_td_dim_names")


def _probe_unchecked_td() -> bool:
    """Whether ``TensorDict._new_unsafe`` (eager, flat source, no names / lock / shared flags) sets exactly the four
    attributes :func:`_unchecked_td` writes, with the same values: then the two build the same TensorDict."""
    try:
        value = torch.zeros(1)
        ref = TensorDict._new_unsafe({"a": value}, batch_size=EMPTY_SIZE, device=torch.device("cpu"))
        d = ref.__dict__
        return (
            type(ref) is TensorDict
            and tuple(sorted(d)) == tuple(sorted(_TD_ATTRS))
            and type(d["_tensordict"]) is dict
            and d["_tensordict"] == {"a": value}
            and d["_batch_size"] is EMPTY_SIZE
            and d["_device"] == torch.device("cpu")
            and d["_td_dim_names"] is None
        )
    except Exception:  # noqa: BLE001 - any other tensordict layout: use _new_unsafe
        return False


#: True when :func:`_unchecked_td` writes the TensorDict's attributes itself (this tensordict version's layout);
#: False: it calls ``TensorDict._new_unsafe``.
UNCHECKED_TD_DIRECT = _probe_unchecked_td()
_new_object = object.__new__


def _unchecked_td(data: dict, device) -> TensorDict:
    """``TensorDict._new_unsafe(data, batch_size=(), device=device)`` for a flat dict of validated values that
    this TensorDict then owns: the same four attributes, set without its per-call checks (``is_compiling``,
    MPS, the nested-dict scan): about 3 us a step less warm for two TensorDicts."""
    if not UNCHECKED_TD_DIRECT:
        return TensorDict._new_unsafe(data, batch_size=EMPTY_SIZE, device=device)
    td = _new_object(TensorDict)
    td.__dict__.update(_device=device, _tensordict=data, _batch_size=EMPTY_SIZE, _td_dim_names=None)
    return td


def step_output(observation: dict, root: dict, others, device) -> TensorDictBase:
    """Build one reset / step output TensorDict from already-validated tensors, with no per-entry checks.

    Args:
        observation: the entries of the ``"observation"`` sub-tensordict (name -> tensor), unbatched.
        root: the root entries (key -> tensor or ``NonTensorData``). The ``"observation"`` sub-tensordict
            goes first, or where ``root`` holds an ``"observation"`` placeholder (any value).
        others: ``(nested key, tensor)`` pairs set afterwards (images mapped outside ``"observation"``).
        device: the env's device.

    Returns:
        a TensorDict with batch size ``()`` on ``device`` (built on the CPU and moved for another device).

    Examples:
        >>> td = step_output({"state": torch.zeros(3)}, {"success": flag(False)}, [], "cpu")
        >>> td["observation", "state"].shape, td.device
        (torch.Size([3]), device(type='cpu'))
    """
    cpu = device if type(device) is torch.device and device.type == "cpu" else output_device(device)
    sub = _unchecked_td(dict(observation), cpu)
    if keys.OBSERVATION in root:  # a placeholder: keeps its place in the key order
        data = dict(root)
        data[keys.OBSERVATION] = sub
    else:
        data = {keys.OBSERVATION: sub, **root}
    out = _unchecked_td(data, cpu)
    for key, value in others:
        out.set(key, value)
    if cpu is None and device is not None:
        out = out.to(device)
    return out


class FastStepMixin:
    """Skips torchrl's per-step output post-processing for wrappers whose ``_step`` already writes it right.

    :meth:`EnvBase._step_proc_data <torchrl.envs.EnvBase>` reshapes every reward to its spec's shape and
    fills in missing ``done`` / ``terminated`` / ``truncated`` entries, each step. The wrappers of this package
    always write a float32 ``(1,)`` reward and all three bool ``(1,)`` flags, so there is nothing to fix: the
    check is skipped unless ``run_type_checks=True`` (then torchrl's full check, type checks included, runs).
    ``check_env_specs`` validates the same outputs against the specs.
    """

    def _step_proc_data(self, next_tensordict_out):
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _language_data(self) -> NonTensorData:
        """One ``NonTensorData`` of ``language_instruction``, shared by the outputs (a new one costs ~4 us a step).

        Rebuilt when ``language_instruction`` is reassigned, or when a consumer locked the shared one.
        """
        text = self.language_instruction
        cached = self.__dict__.get("_language_cache")
        if cached is None or cached[0] != text or cached[1].is_locked:
            cached = (text, NonTensorData(text, batch_size=EMPTY_SIZE, device=output_device(self.device)))
            self.__dict__["_language_cache"] = cached
        return cached[1]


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
