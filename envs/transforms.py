"""Observation transforms shared by the envs and the data pipeline: :func:`make_transforms`, :class:`RandomShift`.

The envs emit uint8 CHW images; :func:`make_transforms` returns a torchrl ``Compose`` that turns them into
float images in [0, 1] at the model's resolution, optionally applies a random-shift augmentation (DrQ:
pad by ``p`` pixels, replicate the border, crop back at a random offset), and concatenates low-dimensional
entries into one proprio vector. The same ``Compose`` works on an env (``TransformedEnv(env, t)``) and on
replay-buffer samples (``t(td)``), with any leading batch dims.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import CatTensors, Compose, Resize, ToTensorImage, Transform

from torchrl_skills import keys

__all__ = ["make_transforms", "RandomShift", "PadObservation"]


class RandomShift(Transform):
    """Random-shift augmentation: pad by ``pad`` pixels (replicated border), crop back at a random offset.

    Each image of the batch gets its own integer offset in [-pad, pad] on both axes. Applied only in
    training mode (``transform.train()``, the default); ``transform.eval()`` makes it the identity. Works on
    float images of shape ``(..., C, H, W)``.

    Args:
        pad: the maximum shift in pixels (0 = identity).

    Keyword Args:
        in_keys: image keys (default ``[keys.IMAGE]``).
        out_keys: output keys (default ``in_keys``).
        seed: seed of the private generator (``None``: torch's global RNG).

    Reference:
        Yarats, Kostrikov, Fergus, "Image Augmentation Is All You Need" (DrQ), ICLR 2021.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = RandomShift(4, in_keys=[("observation", "image")], seed=0)
        >>> td = TensorDict({("observation", "image"): torch.rand(2, 3, 32, 32)}, [2])
        >>> t(td)["observation", "image"].shape
        torch.Size([2, 3, 32, 32])
    """

    def __init__(self, pad: int, *, in_keys: Sequence[NestedKey] | None = None, out_keys=None, seed: int | None = None):
        if int(pad) < 0:
            raise ValueError(f"RandomShift: pad must be >= 0 pixels, got {pad}")
        in_keys = list(in_keys) if in_keys is not None else [keys.IMAGE]
        super().__init__(in_keys=in_keys, out_keys=list(out_keys) if out_keys is not None else in_keys)
        self.pad = int(pad)
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))

    def _apply_transform(self, image: torch.Tensor) -> torch.Tensor:
        if self.pad == 0 or not self.training:
            return image
        if not torch.is_floating_point(image):
            raise TypeError(f"RandomShift needs float images (apply ToTensorImage first), got {image.dtype}")
        *batch, c, h, w = image.shape
        flat = image.reshape(-1, c, h, w)
        n, p = flat.shape[0], self.pad
        padded = F.pad(flat, (p, p, p, p), mode="replicate")
        offsets = torch.randint(0, 2 * p + 1, (2, n), generator=self.generator).to(image.device)
        rows = (offsets[0, :, None] + torch.arange(h, device=image.device))[:, None, :, None]
        cols = (offsets[1, :, None] + torch.arange(w, device=image.device))[:, None, None, :]
        idx = torch.arange(n, device=image.device)[:, None, None, None]
        chan = torch.arange(c, device=image.device)[None, :, None, None]
        return padded[idx, chan, rows, cols].reshape(*batch, c, h, w)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(pad={self.pad}, keys={self.in_keys})"


def make_transforms(
    image_keys: Sequence[NestedKey] = (keys.IMAGE, keys.WRIST_IMAGE),
    image_size: int | tuple[int, int] | None = 84,
    random_shift: int = 0,
    state_keys: Sequence[NestedKey] = (keys.STATE,),
    out_key: NestedKey = keys.STATE,
    *,
    seed: int | None = None,
) -> Compose:
    """The standard observation pipeline: ``ToTensorImage`` -> ``Resize`` -> ``RandomShift`` -> ``CatTensors``.

    Args:
        image_keys: uint8 CHW image entries to convert to float [0, 1] (``()``: no image transforms).
        image_size: output size, an int (square) or ``(height, width)``; ``None`` keeps the env's size.
            (torchrl's ``Resize(w, h)`` produces ``H = w, W = h``; this function passes the pair so that the
            result is ``height x width``.)
        random_shift: pad/crop shift in pixels for :class:`RandomShift` (0 = off; 4 at 84 px is DrQ's).
        state_keys: low-dimensional entries concatenated, in order, into ``out_key`` (kept as they are when
            ``state_keys == (out_key,)``; ``()`` to skip).
        out_key: the concatenated proprio key.

    Keyword Args:
        seed: seed of the random-shift generator.

    Returns:
        a ``torchrl.envs.transforms.Compose``.

    Raises:
        ValueError: a non-positive size or a negative shift.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = make_transforms(image_keys=[("observation", "image")], image_size=64, random_shift=4,
        ...                     state_keys=[("observation", "state"), ("observation", "object_state")],
        ...                     out_key=("observation", "proprio"))
        >>> td = TensorDict({("observation", "image"): torch.zeros(2, 3, 84, 84, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(2, 9),
        ...                  ("observation", "object_state"): torch.zeros(2, 10)}, [2])
        >>> out = t(td)
        >>> out["observation", "image"].shape, out["observation", "image"].dtype, out["observation", "proprio"].shape
        (torch.Size([2, 3, 64, 64]), torch.float32, torch.Size([2, 19]))
    """
    image_keys = list(image_keys)
    state_keys = list(state_keys)
    if random_shift < 0:
        raise ValueError(f"random_shift must be >= 0 pixels, got {random_shift}")
    transforms: list[Transform] = []
    if image_keys:
        transforms.append(ToTensorImage(in_keys=image_keys, shape_tolerant=True))
        if image_size is not None:
            height, width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
            if height <= 0 or width <= 0:
                raise ValueError(f"image_size must be positive, got {image_size!r}")
            transforms.append(Resize(int(height), int(width), in_keys=image_keys))
        if random_shift:
            transforms.append(RandomShift(random_shift, in_keys=image_keys, seed=seed))
    if state_keys and state_keys != [out_key]:
        transforms.append(CatTensors(in_keys=state_keys, out_key=out_key, del_keys=False, sort=False))
    return Compose(*transforms)


class PadObservation(Transform):
    """Zero-pad a 1-d observation entry to ``size`` (e.g. object states of different tasks to one width).

    Multitask demos need one schema: robosuite's ``object-state`` is 10-d in Lift, 14-d in PickPlace* and 23-d in
    Stack, so collection and evaluation envs both pad it to the largest.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> t = PadObservation(keys.OBJECT_STATE, 5)
        >>> t(TensorDict({keys.OBJECT_STATE: torch.ones(2, 3)}, [2]))[keys.OBJECT_STATE].tolist()
        [[1.0, 1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.0, 0.0]]
    """

    def __init__(self, key=keys.OBJECT_STATE, size: int = 0):
        if size < 1:
            raise ValueError(f"PadObservation: size must be >= 1, got {size}")
        super().__init__(in_keys=[key], out_keys=[key])
        self.size = int(size)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[-1]
        if n > self.size:
            raise ValueError(f"PadObservation: {self.in_keys[0]!r} has {n} dims, more than size={self.size}; raise the size")
        if n == self.size:
            return obs
        return torch.cat([obs, obs.new_zeros(*obs.shape[:-1], self.size - n)], -1)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        from torchrl.data.tensor_specs import Unbounded

        key = self.in_keys[0]
        spec = observation_spec[key]
        observation_spec[key] = Unbounded(shape=(*spec.shape[:-1], self.size), dtype=spec.dtype, device=spec.device)
        return observation_spec
