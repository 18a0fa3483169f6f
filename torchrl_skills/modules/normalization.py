"""Per-dimension input standardisation stored in the model, as robomimic and LeRobot normalise observations.

:class:`InputNormalizer` holds the mean and std of one low-dimensional input (the proprio, the object state) as
buffers, so they travel in every checkpoint's ``state_dict`` and apply identically in training, in acting and in
finetuning (which loads them with the pretrained weights and never refits them). A fresh normalizer is the
identity until :func:`fit_input_normalization` sets its statistics from the training demos.

Why: Paper A's subpolicy compresses the raw proprio as ``tanh(W(z)·[s; 1])``. robosuite's Panda joint angles have
means of −1.99 and 2.62 with std 0.27–0.46 and the gripper qpos a std of 0.009, so on raw inputs the compression
saturates (measured: |c| > 0.99 on 100 % of Lift steps after pretraining) and π^A's action becomes constant within
a skill.

Examples:
    >>> import torch
    >>> norm = InputNormalizer(3, key="x")
    >>> norm(torch.ones(2, 3)).tolist()  # identity until fitted
    [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    >>> norm.set_statistics(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 0.0, 0.5]))
    >>> norm(torch.tensor([[3.0, 2.0, 4.0]])).tolist()  # a constant dim (std 0) is centred, not scaled
    [[1.0, 0.0, 2.0]]
"""
from __future__ import annotations

import logging

import torch
from torch import nn

__all__ = ["InputNormalizer", "fit_input_normalization", "input_statistics", "MIN_STD"]

log = logging.getLogger(__name__)

#: below this std a dimension counts as constant in the training demos: it is centred but not scaled, so that a
#: value it never took in training (a zero-padded object slot that a held-out task fills) is not blown up. The
#: gripper qpos (std 0.009 on robosuite demos) stays above it.
MIN_STD = 1e-4


class InputNormalizer(nn.Module):
    """``(x - mean) / std`` over the last dim, with the statistics as buffers (identity until fitted).

    Args:
        dim (int): size of the input's last dim.

    Keyword Args:
        key: the TensorDict key of the input it normalises (:func:`fit_input_normalization` reads the
            statistics of that key from the demos).
    """

    def __init__(self, dim: int, *, key=None) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"InputNormalizer: dim must be >= 1, got {dim}")
        self.dim, self.key = int(dim), key
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Sets the statistics; dims with ``std < MIN_STD`` keep a std of 1 (centred only).

        Raises:
            ValueError: a shape other than ``[dim]``, or a non-finite value.
        """
        mean, std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != (self.dim,) or std.shape != (self.dim,):
            raise ValueError(f"InputNormalizer({self.key!r}): statistics of shape {tuple(mean.shape)} / "
                             f"{tuple(std.shape)}, expected ({self.dim},)")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError(f"InputNormalizer({self.key!r}): non-finite statistics (mean {mean.tolist()}, std "
                             f"{std.tolist()}); the demos hold NaN or inf in {self.key!r}")
        with torch.no_grad():
            self.mean.copy_(mean)
            self.std.copy_(torch.where(std < MIN_STD, torch.ones_like(std), std))
            self.fitted.fill_(True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.dim:
            raise ValueError(f"InputNormalizer({self.key!r}): input has {x.shape[-1]} dims, expected {self.dim}")
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, key={self.key!r}, fitted={bool(self.fitted)}"


def input_statistics(dataset, key) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and std (population) of ``key`` over every step of a
    :class:`~torchrl_skills.data.DemoDataset` (the training demos).

    Raises:
        KeyError: the demos have no such entry (the message names the dataset and the keys it has).
    """
    td = dataset.td
    if key not in td.keys(True, True):
        raise KeyError(f"{getattr(dataset, 'root', 'the dataset')}: the demos have no {key!r} entry to normalise "
                       f"(found: {sorted(map(str, td.keys(True, True)))[:12]}); build the model with "
                       "normalize_inputs=False, or give demos that record it")
    x = td.get(key).to(torch.float64)
    x = x.reshape(-1, x.shape[-1])
    return x.mean(0).float(), x.std(0, unbiased=False).float()


def fit_input_normalization(model: nn.Module, dataset, *, refit: bool = False) -> dict:
    """Sets every :class:`InputNormalizer` of ``model`` from the statistics of its key in ``dataset``.

    Normalizers that are already fitted are left alone unless ``refit`` (a finetuned model keeps its pretraining
    statistics). Returns ``{str(key): {"mean": [...], "std": [...]}}`` of what was set.
    """
    out, cache = {}, {}
    for name, module in model.named_modules():
        if not isinstance(module, InputNormalizer) or (bool(module.fitted) and not refit):
            continue
        if module.key not in cache:
            cache[module.key] = input_statistics(dataset, module.key)
        mean, std = cache[module.key]
        module.set_statistics(mean, std)
        out[str(module.key)] = {"mean": [round(float(v), 5) for v in mean], "std": [round(float(v), 5) for v in std]}
        log.debug("input normalisation of %s (%s): mean %s std %s", name, module.key, out[str(module.key)]["mean"],
                  out[str(module.key)]["std"])
    return out
