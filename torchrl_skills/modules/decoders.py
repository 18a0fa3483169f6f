"""Image decoders for the reconstruction and forward-prediction objectives.

:class:`FitVidDecoder` mirrors :class:`~torchrl_skills.modules.fitvid.FitVidEncoder`
without any encoder-decoder skip connection (Paper B, Appendix A.1). A linear map
takes the latent (optionally concatenated with a conditioning vector, e.g. the
actions of an action-conditioned forward model) to the encoder's last feature map;
then, stage by stage in reverse, ``blocks_per_stage`` FitVid blocks at that
stage's width and resolution, a nearest-neighbour upsampling to the previous
stage's resolution, and a 3x3 convolution to the previous stage's width (the
mirror of the encoder's stride-2 convolution). After the last upsampling to the
input resolution, BN -> Swish -> conv3x3 -> sigmoid gives per-pixel means in
``[0, 1]``.

Reference:
    Paper B, §3 (beta-VAE decoder p_theta(I | z)) and Appendix A.1.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_skills.modules.fitvid import FitVidBlock, _check_widths, fitvid_stage_sizes

__all__ = ["FitVidDecoder"]


class FitVidDecoder(nn.Module):
    """Latent ``[*B, latent_dim]`` (+ condition ``[*B, cond_dim]``) -> image ``[*B, C, H, W]`` in ``[0, 1]``.

    Args:
        latent_dim (int): latent size. Defaults to 256.

    Keyword Args:
        out_channels (int): image channels. Defaults to 3.
        image_size (int): square output resolution. Defaults to 64.
        widths (sequence of int): the *encoder's* widths, in encoder order; the decoder
            runs them in reverse. Defaults to ``(64, 128, 256, 512)``.
        blocks_per_stage (int): FitVid blocks per stage. Defaults to 2.
        se_reduction (int): squeeze-excite reduction. Defaults to 16.
        cond_dim (int): size of an extra conditioning vector concatenated to the latent
            (0 = none). Defaults to 0.

    Examples:
        >>> from torchrl_skills.modules.fitvid import FITVID_PRESETS
        >>> dec = FitVidDecoder(**FITVID_PRESETS["smoke"], image_size=84, cond_dim=4)
        >>> img = dec(torch.randn(2, 16), torch.randn(2, 4))
        >>> img.shape, img.dtype
        (torch.Size([2, 3, 84, 84]), torch.float32)
    """

    def __init__(
        self,
        latent_dim: int = 256,
        *,
        out_channels: int = 3,
        image_size: int = 64,
        widths: Sequence[int] = (64, 128, 256, 512),
        blocks_per_stage: int = 2,
        se_reduction: int = 16,
        cond_dim: int = 0,
    ) -> None:
        super().__init__()
        widths = _check_widths(widths, blocks_per_stage)
        if cond_dim < 0:
            raise ValueError(f"cond_dim must be >= 0, got {cond_dim}")
        self.latent_dim = latent_dim
        self.out_channels = out_channels
        self.image_size = image_size
        self.cond_dim = cond_dim
        sizes = fitvid_stage_sizes(image_size, len(widths))
        rev = tuple(reversed(widths))
        self._base = (rev[0], sizes[-1], sizes[-1])
        self.fc = nn.Linear(latent_dim + cond_dim, rev[0] * sizes[-1] ** 2)
        # stage s runs blocks at width rev[s] and resolution sizes[-1-s], then upsamples to sizes[-2-s]
        # and maps to width rev[s+1] (the last stage goes to the output head instead)
        self._up_sizes = list(reversed(sizes[:-1]))
        self.stages = nn.ModuleList(
            nn.Sequential(*[FitVidBlock(w, se_reduction=se_reduction) for _ in range(blocks_per_stage)]) for w in rev
        )
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3, padding=1) for a, b in zip(rev[:-1], rev[1:]))
        self.out_norm = nn.BatchNorm2d(rev[-1])
        self.out_conv = nn.Conv2d(rev[-1], out_channels, 3, padding=1)

    def forward(self, latent: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(f"FitVidDecoder expects latents [..., {self.latent_dim}], got {tuple(latent.shape)}")
        if self.cond_dim:
            if cond is None or cond.shape[-1] != self.cond_dim:
                got = None if cond is None else tuple(cond.shape)
                raise ValueError(f"FitVidDecoder built with cond_dim={self.cond_dim} needs a condition [..., {self.cond_dim}], got {got}")
            latent = torch.cat([latent, cond.to(latent.dtype)], -1)
        elif cond is not None:
            raise ValueError("FitVidDecoder built with cond_dim=0 got a condition; build it with cond_dim=<size>")
        batch = latent.shape[:-1]
        h = self.fc(latent.reshape(-1, latent.shape[-1])).view(-1, *self._base)
        for s, (size, stage) in enumerate(zip(self._up_sizes, self.stages)):
            h = F.interpolate(stage(h), size=(size, size), mode="nearest")
            if s < len(self.convs):
                h = self.convs[s](h)
        out = torch.sigmoid(self.out_conv(F.silu(self.out_norm(h))))
        return out.reshape(*batch, self.out_channels, self.image_size, self.image_size)
