"""Time-contrastive InfoNCE (TCN) objective (Paper B §3).

For quadruples ``(I_i, I_j, I_k, I')`` with ``i < j < k`` from one video and ``I'`` from another
video, Paper B minimises

    L_tcn = - sum log( e^{S(i,j)} / (e^{S(i,j)} + e^{S(i,k)} + e^{S(i,')}) ),
    S(a, b) = -|| q(I_a) - q(I_b) ||_2^2,

i.e. a cross-entropy over the three logits ``[S(i,j), S(i,k), S(i,')]`` with the first as the
positive. Here the sum is averaged over quadruples (``reduction="mean"``, default; ``"sum"`` gives
the paper's sum; the two differ by the batch size only).

Sampling (:func:`sample_tcn_triplets`), from a ``[B, T]`` batch of videos and its valid-step mask:
for each video with ``n >= 3`` valid frames (in increasing time order ``v_0 < ... < v_{n-1}``),
``i`` is drawn uniformly from ranks ``[0, n-3]``, then ``j`` uniformly from ``[i+1, n-2]``, then
``k`` uniformly from ``[j+1, n-1]``; the other video is drawn uniformly among the *other* rows of
the batch and its frame uniformly among that row's valid frames. No actions are needed.

Reference:
    Paper B, §3 (TCN, Sermanet et al. 2018, with the InfoNCE form of Oord et al. 2018; as in R3M).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_skills import keys
from torchrl_skills.objectives._common import KeyedLoss

__all__ = ["TCNLoss", "TCNTriplets", "sample_tcn_triplets", "tcn_logits"]


class TCNTriplets(NamedTuple):
    """Indices of sampled quadruples, each ``[N]`` int64: anchor frame ``(video, i)``, positive
    ``(video, j)``, negative ``(video, k)``, other-video frame ``(other_video, other_frame)``."""

    video: torch.Tensor
    i: torch.Tensor
    j: torch.Tensor
    k: torch.Tensor
    other_video: torch.Tensor
    other_frame: torch.Tensor


def _uniform_int(low: torch.Tensor, high: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Uniform integers in ``[low, high]`` (inclusive, elementwise)."""
    u = torch.rand(low.shape, generator=generator, device=low.device)
    return low + (u * (high - low + 1).to(u.dtype)).long().clamp_max(high - low)


def sample_tcn_triplets(
    mask: torch.Tensor,
    *,
    num_per_video: int = 1,
    generator: torch.Generator | None = None,
) -> TCNTriplets:
    """Draws ``(i < j < k)`` within a video and a frame of another video, for each usable video.

    Args:
        mask (Tensor): ``[B, T]`` bool, valid steps of each video (need not be a prefix).

    Keyword Args:
        num_per_video (int): quadruples drawn per video. Defaults to 1.
        generator (torch.Generator, optional): random source. Defaults to torch's global one.

    Returns:
        TCNTriplets: ``N = num_per_video * (#videos with >= 3 valid frames)`` quadruples.

    Raises:
        ValueError: fewer than 2 videos with a valid frame, or no video with 3 valid frames.

    Examples:
        >>> mask = torch.ones(4, 10, dtype=torch.bool)
        >>> t = sample_tcn_triplets(mask, num_per_video=2, generator=torch.Generator().manual_seed(0))
        >>> t.i.shape, bool(((t.i < t.j) & (t.j < t.k)).all()), bool((t.other_video != t.video).all())
        (torch.Size([8]), True, True)
    """
    if mask.ndim != 2:
        raise ValueError(f"mask must be [B, T], got shape {tuple(mask.shape)}")
    if num_per_video < 1:
        raise ValueError(f"num_per_video must be >= 1, got {num_per_video}")
    mask = mask.bool()
    B, T = mask.shape
    lengths = mask.sum(1)
    if int((lengths > 0).sum()) < 2:
        raise ValueError(f"TCN needs frames from at least 2 videos; the batch has {int((lengths > 0).sum())} non-empty video(s)")
    usable = torch.nonzero(lengths >= 3).squeeze(-1)
    if usable.numel() == 0:
        raise ValueError(f"TCN needs videos with >= 3 valid frames; longest has {int(lengths.max())}")
    # valid time indices of each row, in increasing order, first lengths[b] entries
    order = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices
    video = usable.repeat_interleave(num_per_video)
    n = lengths[video]
    zero = torch.zeros_like(n)
    ri = _uniform_int(zero, n - 3, generator)
    rj = _uniform_int(ri + 1, n - 2, generator)
    rk = _uniform_int(rj + 1, n - 1, generator)
    # other video: uniformly among rows != video that have a valid frame
    nonempty = lengths > 0
    weights = nonempty.unsqueeze(0).expand(video.numel(), B).clone().float()
    weights[torch.arange(video.numel()), video] = 0.0
    other = torch.multinomial(weights, 1, generator=generator).squeeze(-1)
    ro = _uniform_int(torch.zeros_like(other), lengths[other] - 1, generator)
    return TCNTriplets(
        video=video,
        i=order[video, ri],
        j=order[video, rj],
        k=order[video, rk],
        other_video=other,
        other_frame=order[other, ro],
    )


def tcn_logits(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``[N, 3]`` logits ``[S(i,j), S(i,k), S(i,')]`` with ``S(a, b) = -||a - b||^2``.

    Examples:
        >>> z = torch.zeros(2, 4)
        >>> logits = tcn_logits(z, z, z + 1, z + 2)
        >>> logits.shape, logits.argmax(-1).tolist()
        (torch.Size([2, 3]), [0, 0])
    """
    def sim(a, b):
        return -(a - b).pow(2).sum(-1)

    return torch.stack([sim(anchor, positive), sim(anchor, negative), sim(anchor, other)], -1)


class TCNLoss(KeyedLoss):
    """Time-contrastive InfoNCE with similarity ``-||z_a - z_b||^2`` (Paper B §3).

    Args:
        encoder (nn.Module): ``encoder(image [N, C, H, W]) -> [N, D]``.

    Keyword Args:
        num_per_video (int): quadruples per video per call. Defaults to 1.
        reduction (str): ``"mean"`` or ``"sum"`` over quadruples. Defaults to ``"mean"``.
        generator (torch.Generator, optional): random source for the sampler.

    Reads ``image`` ``[B, T, C, H, W]`` (B >= 2) and ``mask`` ``[B, T]`` (optional; all valid if
    absent). All ``4 N`` frames go through the encoder in one batch. Writes ``loss_tcn`` and the
    detached metrics ``accuracy`` (share of quadruples whose positive has the largest logit),
    ``distance_positive``, ``distance_negative``, ``distance_other`` (mean squared distances).

    Reference:
        Paper B, §3, L_tcn.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules import FitVidEncoder, FITVID_PRESETS
        >>> loss = TCNLoss(FitVidEncoder(**FITVID_PRESETS["smoke"]))
        >>> td = TensorDict({keys.IMAGE: torch.rand(3, 6, 3, 64, 64)}, [3, 6])
        >>> loss(td)["loss_tcn"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read by the loss.

        Attributes:
            image (NestedKey): video frames ``[B, T, C, H, W]``. Defaults to ``keys.IMAGE``.
            mask (NestedKey): valid-step mask (optional entry). Defaults to ``keys.MASK``.
        """

        image: NestedKey = keys.IMAGE
        mask: NestedKey = keys.MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_tcn", "accuracy", "distance_positive", "distance_negative", "distance_other"]

    encoder: nn.Module
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams

    def __init__(
        self,
        encoder: nn.Module,
        *,
        num_per_video: int = 1,
        reduction: str = "mean",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction={reduction!r}; expected 'mean' or 'sum'")
        if num_per_video < 1:
            raise ValueError(f"num_per_video must be >= 1, got {num_per_video}")
        self.num_per_video = int(num_per_video)
        self.reduction = reduction
        self.generator = generator
        self.convert_to_functional(encoder, "encoder")

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        image, mask = self._videos(tensordict)
        t = sample_tcn_triplets(mask, num_per_video=self.num_per_video, generator=self.generator)
        frames = torch.cat(
            [image[t.video, t.i], image[t.video, t.j], image[t.video, t.k], image[t.other_video, t.other_frame]]
        )
        with self.encoder_params.to_module(self.encoder):
            z = self.encoder(frames)
        za, zp, zn, zo = z.chunk(4)
        logits = tcn_logits(za, zp, zn, zo)
        target = torch.zeros(logits.shape[0], dtype=torch.long, device=logits.device)
        loss = F.cross_entropy(logits, target, reduction=self.reduction)
        d = -logits.detach()
        return TensorDict(
            {
                "loss_tcn": loss,
                "accuracy": (logits.detach().argmax(-1) == 0).float().mean(),
                "distance_positive": d[:, 0].mean(),
                "distance_negative": d[:, 1].mean(),
                "distance_other": d[:, 2].mean(),
            }
        )
