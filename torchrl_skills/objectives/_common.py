"""Pieces shared by the Paper B losses (beta-VAE, forward prediction, TCN, Gaussian BC).

* :func:`valid_mask`: reads the optional valid-step mask of a ``batch_time`` batch
  (``("collector", "mask")`` by default) and checks it against the batch shape.
* :class:`KeyedLoss`: a :class:`~torchrl.objectives.LossModule` base for losses whose only
  configurable entries are the fields of their ``_AcceptedKeys`` (no value estimator):
  ``set_keys(...)`` returns ``self``, ``in_keys`` lists the accepted keys in declaration order,
  and :meth:`KeyedLoss._entry` / :meth:`KeyedLoss._videos` fetch the input entries with errors
  that name the key and the ``set_keys`` call that changes it.
"""
from __future__ import annotations

from dataclasses import fields

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["KeyedLoss", "valid_mask"]


def valid_mask(tensordict: TensorDictBase, mask_key: NestedKey, shape: torch.Size) -> torch.Tensor | None:
    """The bool mask at ``mask_key`` with shape ``shape`` (trailing singleton dims dropped), or None if absent.

    Raises:
        ValueError: the mask does not have the batch shape ``shape``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"mask": torch.ones(2, 3, 1, dtype=torch.uint8)}, [2, 3])
        >>> m = valid_mask(td, "mask", td.batch_size)
        >>> m.shape, m.dtype
        (torch.Size([2, 3]), torch.bool)
        >>> valid_mask(td, "other", td.batch_size) is None
        True
    """
    mask = tensordict.get(mask_key, None)
    if mask is None:
        return None
    mask = mask.bool()
    while mask.ndim > len(shape) and mask.shape[-1] == 1:
        mask = mask.squeeze(-1)
    if mask.shape != shape:
        raise ValueError(f"mask {mask_key!r} has shape {tuple(mask.shape)}, expected the batch shape {tuple(shape)}")
    return mask


class KeyedLoss(LossModule):
    """LossModule base for losses configured only through their ``_AcceptedKeys`` entries.

    Subclasses define the nested ``_AcceptedKeys`` dataclass (and ``default_keys = _AcceptedKeys``)
    as torchrl expects. This base adds:

    * ``set_keys(**kwargs)`` that returns ``self`` (so it chains);
    * a no-op ``_forward_value_estimator_keys`` (these losses have no value estimator);
    * ``in_keys``: the accepted keys in the order the dataclass declares them (override it where
      some keys are read only in some configurations);
    * ``_entry(tensordict, name)``: the entry at ``tensor_keys.<name>``, or a KeyError naming the
      loss, the key and ``set_keys(<name>=...)``;
    * ``_videos(tensordict)``: the ``image`` entry as ``[B, T, C, H, W]`` videos and their
      ``[B, T]`` valid-step mask (from the ``mask`` entry; all valid if absent).

    Examples:
        >>> from dataclasses import dataclass
        >>> from tensordict import TensorDict
        >>> class MeanImage(KeyedLoss):
        ...     @dataclass
        ...     class _AcceptedKeys:
        ...         image: NestedKey = "image"
        ...         mask: NestedKey = "mask"
        ...     default_keys = _AcceptedKeys
        ...     def forward(self, td):
        ...         image, mask = self._videos(td)
        ...         return TensorDict({"loss_mean": image[mask].mean()})
        >>> loss = MeanImage().set_keys(image=("obs", "rgb"))
        >>> loss.in_keys
        [('obs', 'rgb'), 'mask']
        >>> loss(TensorDict({("obs", "rgb"): torch.zeros(2, 3, 1, 4, 4)}, [2, 3]))["loss_mean"].shape
        torch.Size([])
    """

    def set_keys(self, **kwargs) -> "LossModule":
        """Changes the entries read (names of ``_AcceptedKeys``); returns ``self``."""
        super().set_keys(**kwargs)
        return self

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        return [getattr(self.tensor_keys, f.name) for f in fields(self.tensor_keys)]

    def _entry(self, tensordict: TensorDictBase, name: str, *, what: str | None = None) -> torch.Tensor:
        """The entry at ``tensor_keys.<name>``; KeyError naming it (``what`` describes it) if absent."""
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None:
            what = f"{name!r} entry" if what is None else what
            raise KeyError(f"{type(self).__name__}: no {what} at {key!r} in the input; set_keys({name}=...)")
        return value

    def _videos(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``image`` ``[B, T, C, H, W]`` and its ``[B, T]`` bool mask (all True without a ``mask`` entry)."""
        image = self._entry(tensordict, "image")
        if image.ndim != 5:
            raise ValueError(
                f"{type(self).__name__} needs videos [B, T, C, H, W] (a batch_time sample), "
                f"got {self.tensor_keys.image!r} with shape {tuple(image.shape)}"
            )
        mask = valid_mask(tensordict, self.tensor_keys.mask, image.shape[:2])
        if mask is None:
            mask = torch.ones(image.shape[:2], dtype=torch.bool, device=image.device)
        return image, mask
