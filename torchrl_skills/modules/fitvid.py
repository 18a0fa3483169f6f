"""FitVid-style convolutional encoder (no encoder-decoder skip connections).

Paper B (Appendix A.1) uses the encoder of FitVid for every representation it
pretrains: "blocks", each a sequence of convolution, batch normalisation, Swish
and a squeeze-and-excite unit, compressing a 64x64 (MetaWorld) or 84x84
(RoboMimic) image to a 256-d representation. The skip connections FitVid has
between encoder and decoder are removed (they hurt representation quality).

Layout used here, per stage ``s`` with width ``widths[s]``:

* a 3x3 convolution with stride 2 (``widths[s-1] -> widths[s]``, halving the
  resolution, ``ceil(H / 2)``),
* ``blocks_per_stage`` :class:`FitVidBlock` s, each
  ``x + SE(conv3x3(Swish(BN(conv3x3(Swish(BN(x)))))))``.

Then BN -> Swish -> flatten -> linear to ``latent_dim``. With
``variational=True`` a second linear head gives the posterior scale, and
:meth:`FitVidEncoder.posterior` returns ``(loc, scale)`` for the beta-VAE and
forward-prediction objectives; ``forward`` always returns the deterministic
representation (the posterior mean).

Image convention (all encoders of this package): uint8 images in ``[0, 255]``
are divided by 255; float images are taken to be in ``[0, 1]`` already (what
torchrl's ``ToTensorImage`` produces). Inputs may have any number of leading
batch dimensions, ``[*B, C, H, W]``, including none (one unbatched image ``[C, H, W]``, as an
unbatched env emits, gives a ``[latent_dim]`` output).

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning
    from Videos Hard for Control?", Appendix A.1; Babaeizadeh et al., "FitVid:
    Overfitting in Pixel-Level Video Prediction", 2021.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "FITVID_PRESETS",
    "FitVidBlock",
    "FitVidEncoder",
    "SqueezeExcite",
    "fitvid_stage_sizes",
    "to_float_image",
]

#: Encoder / decoder sizes per scale preset. ``paper`` is FitVid's width progression
#: (64, 128, 256, 512) with a 256-d latent (Paper B, A.1); the others keep the code path
#: and shrink only the sizes so that a 2-core CPU can train them.
FITVID_PRESETS: dict[str, dict] = {
    "smoke": {"widths": (8, 16), "blocks_per_stage": 1, "latent_dim": 16},
    "cpu": {"widths": (16, 32, 64, 128), "blocks_per_stage": 1, "latent_dim": 256},
    "paper": {"widths": (64, 128, 256, 512), "blocks_per_stage": 2, "latent_dim": 256},
}


def to_float_image(image: torch.Tensor) -> torch.Tensor:
    """Converts an image batch to float in ``[0, 1]``.

    uint8 tensors are divided by 255; floating tensors are returned unchanged
    (assumed to be in ``[0, 1]`` already, as after ``ToTensorImage``).

    Examples:
        >>> x = torch.full((2, 3, 4, 4), 255, dtype=torch.uint8)
        >>> to_float_image(x).dtype, bool((to_float_image(x) == 1).all())
        (torch.float32, True)
    """
    if image.dtype == torch.uint8:
        return image.float().div_(255.0)
    if not torch.is_floating_point(image):
        raise TypeError(
            f"image tensor has dtype {image.dtype}; expected uint8 in [0, 255] or a float in [0, 1]"
        )
    return image


def fitvid_stage_sizes(image_size: int, num_stages: int) -> list[int]:
    """Spatial sizes ``[H, ceil(H/2), ...]`` after each stride-2 stage (``num_stages + 1`` entries).

    Examples:
        >>> fitvid_stage_sizes(84, 4)
        [84, 42, 21, 11, 6]
    """
    sizes = [int(image_size)]
    for _ in range(num_stages):
        sizes.append(math.ceil(sizes[-1] / 2))
    return sizes


class SqueezeExcite(nn.Module):
    """Squeeze-and-excite channel gating (Hu et al. 2018).

    Args:
        channels (int): number of input (and output) channels.

    Keyword Args:
        reduction (int): bottleneck ratio. Defaults to 16 (Hu et al.).

    Examples:
        >>> se = SqueezeExcite(32)
        >>> se(torch.randn(2, 32, 8, 8)).shape
        torch.Size([2, 32, 8, 8])
    """

    def __init__(self, channels: int, *, reduction: int = 16) -> None:
        super().__init__()
        hidden = max(channels // reduction, 1)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = x.mean(dim=(-2, -1))
        w = torch.sigmoid(self.fc2(F.silu(self.fc1(w))))
        return x * w[..., None, None]


class FitVidBlock(nn.Module):
    """One FitVid block: ``x + SE(conv(Swish(BN(conv(Swish(BN(x)))))))``.

    Args:
        channels (int): number of channels (kept constant).

    Keyword Args:
        se_reduction (int): squeeze-excite reduction. Defaults to 16.

    Examples:
        >>> block = FitVidBlock(16)
        >>> block(torch.randn(2, 16, 8, 8)).shape
        torch.Size([2, 16, 8, 8])
    """

    def __init__(self, channels: int, *, se_reduction: int = 16) -> None:
        super().__init__()
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.se = SqueezeExcite(channels, reduction=se_reduction)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.bn1(x)))
        h = self.conv2(F.silu(self.bn2(h)))
        return x + self.se(h)


def _check_widths(widths: Sequence[int], blocks_per_stage: int) -> tuple[int, ...]:
    widths = tuple(int(w) for w in widths)
    if len(widths) == 0 or any(w <= 0 for w in widths):
        raise ValueError(f"widths must be a non-empty sequence of positive ints, got {widths!r}")
    if blocks_per_stage < 0:
        raise ValueError(f"blocks_per_stage must be >= 0, got {blocks_per_stage}")
    return widths


class FitVidEncoder(nn.Module):
    """FitVid-style encoder: image ``[*B, C, H, W]`` -> latent ``[*B, latent_dim]``.

    Args:
        in_channels (int): image channels. Defaults to 3.

    Keyword Args:
        image_size (int): square input resolution (64 for MetaWorld, 84 for RoboMimic in
            Paper B). Any size >= 2 ** len(widths) works. Defaults to 64.
        widths (sequence of int): channels per stage; one stride-2 convolution starts each
            stage. Defaults to ``(64, 128, 256, 512)`` (the ``paper`` preset).
        blocks_per_stage (int): :class:`FitVidBlock` s per stage. Defaults to 2.
        latent_dim (int): representation size. Defaults to 256 (Paper B, A.1).
        se_reduction (int): squeeze-excite reduction. Defaults to 16.
        variational (bool): add a posterior-scale head so that :meth:`posterior` returns a
            diagonal Gaussian (needed by the beta-VAE and forward-prediction losses).
            Defaults to False.
        min_scale (float): lower bound added to the softplus posterior scale. Defaults to 1e-4.

    Reference:
        Paper B, Appendix A.1 (FitVid encoder, skip connections removed, 256-d latent).

    Examples:
        >>> enc = FitVidEncoder(**FITVID_PRESETS["smoke"], image_size=64, variational=True)
        >>> x = torch.randint(0, 256, (2, 5, 3, 64, 64), dtype=torch.uint8)
        >>> enc(x).shape
        torch.Size([2, 5, 16])
        >>> loc, scale = enc.posterior(x)
        >>> loc.shape, bool((scale > 0).all())
        (torch.Size([2, 5, 16]), True)
    """

    def __init__(
        self,
        in_channels: int = 3,
        *,
        image_size: int = 64,
        widths: Sequence[int] = (64, 128, 256, 512),
        blocks_per_stage: int = 2,
        latent_dim: int = 256,
        se_reduction: int = 16,
        variational: bool = False,
        min_scale: float = 1e-4,
    ) -> None:
        super().__init__()
        widths = _check_widths(widths, blocks_per_stage)
        if image_size < 2 ** len(widths):
            raise ValueError(
                f"image_size={image_size} is too small for {len(widths)} stride-2 stages; "
                f"use image_size >= {2 ** len(widths)} or fewer widths"
            )
        self.in_channels = in_channels
        self.image_size = image_size
        self.widths = widths
        self.blocks_per_stage = blocks_per_stage
        self.latent_dim = latent_dim
        self.variational = variational
        self.min_scale = min_scale
        self.stage_sizes = fitvid_stage_sizes(image_size, len(widths))

        stages = []
        prev = in_channels
        for w in widths:
            layers = [nn.Conv2d(prev, w, 3, stride=2, padding=1)]
            layers += [FitVidBlock(w, se_reduction=se_reduction) for _ in range(blocks_per_stage)]
            stages.append(nn.Sequential(*layers))
            prev = w
        self.stages = nn.Sequential(*stages)
        self.out_norm = nn.BatchNorm2d(prev)
        flat = prev * self.stage_sizes[-1] ** 2
        self.fc_loc = nn.Linear(flat, latent_dim)
        self.fc_scale = nn.Linear(flat, latent_dim) if variational else None

    def _features(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        if image.ndim < 3:
            raise ValueError(f"expected images [*B, C, H, W] or one image [C, H, W], got shape {tuple(image.shape)}")
        batch = image.shape[:-3]
        x = to_float_image(image).reshape(-1, *image.shape[-3:])
        if x.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(
                f"FitVidEncoder built for images {(self.in_channels, self.image_size, self.image_size)}, "
                f"got {tuple(x.shape[-3:])}; pass image_size=/in_channels= or resize the images"
            )
        h = F.silu(self.out_norm(self.stages(x)))
        return h.flatten(1), batch

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        h, batch = self._features(image)
        return self.fc_loc(h).reshape(*batch, self.latent_dim)

    def posterior(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns the diagonal Gaussian posterior ``(loc, scale)``, each ``[*B, latent_dim]``."""
        if self.fc_scale is None:
            raise ValueError(
                "this FitVidEncoder has no posterior scale head; build it with variational=True "
                "to train it with BetaVAELoss / ForwardPredictionLoss"
            )
        h, batch = self._features(image)
        loc = self.fc_loc(h).reshape(*batch, self.latent_dim)
        scale = (F.softplus(self.fc_scale(h)) + self.min_scale).reshape(*batch, self.latent_dim)
        return loc, scale
