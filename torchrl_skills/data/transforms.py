"""Sample-time transforms for demo batches: uint8 pixels to float, task language from the task table."""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_skills import keys

__all__ = ["ImageToFloat", "image_transform", "AttachLanguage"]


class ImageToFloat(Transform):
    """uint8 CHW pixels (any leading dims) to float in [0, 1], optionally resized (bilinear, antialiased).

    Keys that are absent from a batch are skipped, so one transform serves datasets with or without a wrist
    camera. Meant as a replay-buffer ``transform`` (it runs at sample time, after the memmap read).

    Args:
        in_keys: pixel entries to convert. Defaults to ``[keys.IMAGE, keys.WRIST_IMAGE]``.

    Keyword Args:
        size: ``int`` (square) or ``(H, W)``; ``None`` keeps the stored size.
        dtype: output floating dtype. Defaults to ``torch.float32``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> td = TensorDict({keys.IMAGE: torch.full((2, 4, 3, 8, 8), 255, dtype=torch.uint8)}, [2, 4])
        >>> out = ImageToFloat(size=4)(td)
        >>> out[keys.IMAGE].shape, out[keys.IMAGE].dtype, out[keys.IMAGE].max().item()
        (torch.Size([2, 4, 3, 4, 4]), torch.float32, 1.0)
    """

    def __init__(
        self,
        in_keys: Sequence | None = None,
        *,
        size: int | tuple[int, int] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        in_keys = list(in_keys) if in_keys is not None else [keys.IMAGE, keys.WRIST_IMAGE]
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        if size is not None:
            size = (size, size) if isinstance(size, int) else tuple(size)
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"size must be a positive int or (H, W), got {size!r}")
        if not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating dtype, got {dtype}")
        self.size = size
        self.dtype = dtype

    def _convert(self, x: torch.Tensor, key) -> torch.Tensor:
        if x.dtype != torch.uint8:
            raise TypeError(f"ImageToFloat: {key!r} has dtype {x.dtype}; expected uint8 CHW pixels")
        if x.ndim < 3:
            raise ValueError(f"ImageToFloat: {key!r} has shape {list(x.shape)}; expected [..., C, H, W]")
        x = x.to(self.dtype).div_(255.0)
        if self.size is not None and tuple(x.shape[-2:]) != self.size:
            lead = x.shape[:-3]
            x = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=self.size, mode="bilinear",
                              align_corners=False, antialias=True).clamp_(0.0, 1.0)
            x = x.reshape(*lead, *x.shape[-3:])
        return x

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            value = tensordict.get(in_key, default=None)
            if value is not None:
                tensordict.set(out_key, self._convert(value, in_key))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # noqa: D102
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):  # noqa: D102
        from torchrl.data import Bounded

        for key in self.in_keys:
            if key in observation_spec.keys(True):
                spec = observation_spec[key]
                shape = spec.shape if self.size is None else torch.Size((*spec.shape[:-2], *self.size))
                observation_spec[key] = Bounded(0.0, 1.0, shape=shape, dtype=self.dtype, device=spec.device)
        return observation_spec


def image_transform(keys: Sequence | None = None, size: int | tuple[int, int] | None = None) -> ImageToFloat:
    """The sample-time image path: uint8 CHW → float CHW in [0, 1], optional resize. See :class:`ImageToFloat`.

    Examples:
        >>> t = image_transform(size=64)
        >>> t.size
        (64, 64)
    """
    return ImageToFloat(keys, size=size)


class AttachLanguage(Transform):
    """Write the task instruction (a NonTensorStack of strings) from the integer task id of each step.

    Args:
        languages: ``{task_id: instruction}``.

    Keyword Args:
        task_id_key: where the int64 task id is read (``[..., 1]``). Defaults to ``keys.TASK_ID``.
        out_key: where the strings are written. Defaults to ``keys.LANGUAGE``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> td = TensorDict({keys.TASK_ID: torch.tensor([[[0]], [[1]]])}, [2, 1])
        >>> AttachLanguage({0: "open the drawer", 1: "close it"})(td)[keys.LANGUAGE].tolist()
        [['open the drawer'], ['close it']]
    """

    def __init__(self, languages: Mapping[int, str], *, task_id_key=keys.TASK_ID, out_key=keys.LANGUAGE) -> None:
        super().__init__(in_keys=[task_id_key], out_keys=[out_key])
        self.languages = {int(k): str(v) for k, v in languages.items()}

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        ids = tensordict.get(self.in_keys[0], default=None)
        if ids is None:
            return tensordict
        if ids.shape[-1:] == (1,) and ids.ndim > tensordict.batch_dims:
            ids = ids.squeeze(-1)
        missing = set(ids.unique().tolist()) - set(self.languages)
        if missing:
            raise KeyError(f"AttachLanguage: task ids {sorted(missing)} are not in the task table {sorted(self.languages)}")
        bs = tensordict.batch_size
        if tensordict.batch_dims == 0:
            tensordict.set_non_tensor(self.out_keys[0], self.languages[int(ids)])
            return tensordict
        rows = ids.reshape(bs[0], -1)
        if tensordict.batch_dims >= 2 and bool((rows == rows[:, :1]).all()):
            # one instruction per row (windows, episodes): B objects broadcast over the time dims, not B * T
            value = torch.stack([NonTensorData(self.languages[i], batch_size=bs[1:], device=tensordict.device)
                                 for i in rows[:, 0].tolist()])
        else:
            strings = [self.languages[i] for i in ids.reshape(-1).tolist()]
            value = NonTensorStack.from_list(_nest(strings, list(bs)))
        tensordict.set(self.out_keys[0], value)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # noqa: D102
        return self._call(tensordict)


def _nest(flat: list, shape: list[int]):
    if len(shape) <= 1:
        return flat
    step = len(flat) // shape[0]
    return [_nest(flat[i * step:(i + 1) * step], shape[1:]) for i in range(shape[0])]
