"""The frames and steps of the study's datasets in memory, and an encoder's latents of them (a leaf of ``studies``)."""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["load_steps", "encode_frames"]


def load_steps(dataset, entries: Sequence) -> TensorDictBase:
    """The steps of a demo dataset (or subset) as an in-memory TensorDict holding only ``entries``.

    Raises:
        KeyError: an entry the dataset does not store (the stored keys are listed).
    """
    td = dataset.td
    stored = set(td.keys(True, True))
    missing = [e for e in entries if e not in stored]
    if missing:
        raise KeyError(f"{dataset.root}: no entries {missing} in the dataset (stored: {sorted(map(str, stored))})")
    return td.select(*entries).to_tensordict()


@torch.no_grad()
def encode_frames(encoder: nn.Module, images: torch.Tensor, *, batch_size: int = 256) -> torch.Tensor:
    """The encoder's latents of ``images`` ``[N, C, H, W]`` (eval mode, in chunks), float32 ``[N, D]``."""
    modes = [(m, m.training) for m in encoder.modules()]
    encoder.eval()
    try:
        return torch.cat([encoder(images[i:i + batch_size]) for i in range(0, images.shape[0], batch_size)], 0)
    finally:
        for m, training in modes:  # restore each module's own mode (batch norms may be pinned to eval)
            m.training = training
