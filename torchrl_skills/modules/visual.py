"""ResNet encoders (torchvision, never downloaded), R3M checkpoint loading, TensorDict wrappers.

* :class:`ResNet18Encoder`: torchvision ``resnet18(weights=None)`` trunk (512-d after global
  average pooling) plus a linear projection to ``latent_dim``. Randomly initialised, so it also
  serves as the "random CNN" reference of Paper B §4.
* :class:`R3MEncoder`: the R3M architecture (a torchvision ResNet-18/34/50 with ``fc`` removed,
  512/512/2048-d output) whose weights come from a *local* R3M checkpoint file through
  :func:`load_r3m_state_dict`. Nothing here downloads anything.
* :func:`make_encoder_module`: wraps any encoder (tensors in, tensors out) as a
  ``TensorDictModule`` reading :data:`torchrl_skills.keys.IMAGE` and writing
  :data:`torchrl_skills.keys.LATENT`.

Image convention: uint8 ``[0, 255]`` is divided by 255, floats are taken to be in ``[0, 1]``; the
ResNet encoders then apply the ImageNet mean/std normalisation R3M and torchvision use
(``imagenet_norm=True``). Leading batch dimensions ``[*B, C, H, W]`` are flattened and restored;
an unbatched image ``[C, H, W]`` gives an unbatched latent ``[D]``.

R3M's checkpoint format (facebookresearch/r3m, also read by torchrl's ``R3MTransform``): a dict
``{"r3m": state_dict, ...}`` whose keys are prefixed ``module.convnet.`` (the ResNet),
``module.lang_enc.`` and ``module.lang_rew.`` (language heads, ignored here).

Reference:
    Nair et al., "R3M: A Universal Visual Representation for Robot Manipulation", 2022;
    Paper B §4 (R3M and randomly initialised CNN references).
"""
from __future__ import annotations

import logging
import os
import pickle
from typing import Mapping

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.fitvid import FITVID_PRESETS, FitVidEncoder, to_float_image

__all__ = [
    "ENCODER_KINDS",
    "R3M_PREFIX",
    "R3MEncoder",
    "ResNet18Encoder",
    "load_r3m_state_dict",
    "make_encoder_module",
    "make_visual_encoder",
    "precompute_latents",
]

logger = logging.getLogger(__name__)

#: Key prefix of the ResNet weights inside an R3M checkpoint's ``"r3m"`` state dict.
R3M_PREFIX = "module.convnet."
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_R3M_ARCHS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}


def _torchvision_resnet(name: str) -> nn.Module:
    try:
        from torchvision import models
    except ImportError as err:  # pragma: no cover - torchvision is a dependency
        raise ImportError("ResNet encoders need torchvision: pip install torchvision==0.29.1") from err
    if name not in _R3M_ARCHS:
        raise ValueError(f"unknown ResNet {name!r}; expected one of {sorted(_R3M_ARCHS)}")
    net = getattr(models, name)(weights=None)
    net.fc = nn.Identity()
    return net


class _ImageNetNorm(nn.Module):
    def __init__(self, enabled: bool) -> None:
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std if self.enabled else x


def _flatten_images(image: torch.Tensor, name: str) -> tuple[torch.Tensor, torch.Size]:
    if image.ndim < 3 or image.shape[-3] != 3:
        raise ValueError(f"{name} expects RGB images [*B, 3, H, W] or one image [3, H, W], got shape {tuple(image.shape)}")
    return to_float_image(image).reshape(-1, *image.shape[-3:]), image.shape[:-3]


class ResNet18Encoder(nn.Module):
    """torchvision ResNet-18 (``weights=None``) + linear projection: ``[*B, 3, H, W] -> [*B, latent_dim]``.

    Keyword Args:
        latent_dim (int or None): projection size; ``None`` keeps the 512-d pooled feature.
            Defaults to 256 (the latent size of Paper B).
        imagenet_norm (bool): apply the ImageNet mean/std normalisation. Defaults to True.

    Examples:
        >>> enc = ResNet18Encoder(latent_dim=32)
        >>> enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape
        torch.Size([2, 32])
    """

    def __init__(self, *, latent_dim: int | None = 256, imagenet_norm: bool = True) -> None:
        super().__init__()
        self.norm = _ImageNetNorm(imagenet_norm)
        self.convnet = _torchvision_resnet("resnet18")
        self.proj = nn.Linear(512, latent_dim) if latent_dim is not None else nn.Identity()
        self.latent_dim = 512 if latent_dim is None else latent_dim

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x, batch = _flatten_images(image, type(self).__name__)
        return self.proj(self.convnet(self.norm(x))).reshape(*batch, self.latent_dim)


def load_r3m_state_dict(
    path: str | os.PathLike, *, arch: str = "resnet18", trusted: bool = False
) -> dict[str, torch.Tensor]:
    """Reads an R3M checkpoint file and returns the ResNet (``convnet``) state dict.

    Accepted: R3M's own format ``{"r3m": {"module.convnet.<k>": ..., "module.lang_enc...": ...}}``;
    a bare state dict with the same ``module.convnet.`` prefix; or a bare torchvision ResNet state
    dict (``conv1.weight``, ...; ``fc.*`` entries are dropped). The file is read with
    ``torch.load(weights_only=True)`` (no pickled code runs) unless ``trusted=True``.

    Args:
        path: the checkpoint file (e.g. R3M's ``r3m_18/model.pt``, downloaded by you beforehand).

    Keyword Args:
        arch (str): ``"resnet18"``, ``"resnet34"`` or ``"resnet50"`` (R3M's three models); used to
            check the keys and shapes. Defaults to ``"resnet18"``.
        trusted (bool): allow arbitrary pickled objects in the file (``weights_only=False``); only for
            files from a source you trust. Defaults to False.

    Returns:
        dict: a state dict that ``torchvision.models.<arch>()`` (with ``fc = Identity``) loads strictly.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a torch checkpoint, or its keys/shapes do not match ``arch``.

    Examples:
        >>> import tempfile, os
        >>> net = R3MEncoder(checkpoint=None).convnet
        >>> sd = {"r3m": {R3M_PREFIX + k: v for k, v in net.state_dict().items()}}
        >>> path = os.path.join(tempfile.mkdtemp(), "model.pt")
        >>> torch.save(sd, path)
        >>> len(load_r3m_state_dict(path)) == len(net.state_dict())
        True
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"R3M checkpoint {path!r} does not exist; download R3M's model.pt (r3m_18/34/50) beforehand "
            f"and pass its path (nothing is downloaded at run time)"
        )
    try:
        raw = torch.load(path, map_location="cpu", weights_only=not trusted)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
        raise ValueError(
            f"{path}: could not be read as a torch checkpoint (weights_only={not trusted}): {err}; "
            f"re-save it as {{'r3m': state_dict}} with torch.save, or pass trusted=True for a file you trust"
        ) from err
    if not isinstance(raw, Mapping):
        raise ValueError(f"{path}: expected a dict (R3M format {{'r3m': state_dict}}), got {type(raw).__name__}")
    sd = raw["r3m"] if "r3m" in raw else raw
    if not isinstance(sd, Mapping) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path}: the 'r3m' entry is not a state dict of tensors")
    if any(k.startswith(R3M_PREFIX) for k in sd):
        dropped = [k for k in sd if not k.startswith(R3M_PREFIX)]
        if dropped:
            logger.debug("%s: ignoring %d non-convnet entries (e.g. %s)", path, len(dropped), dropped[0])
        sd = {k[len(R3M_PREFIX):]: v for k, v in sd.items() if k.startswith(R3M_PREFIX)}
    else:
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    reference = _torchvision_resnet(arch).state_dict()
    missing = sorted(set(reference) - set(sd))
    unexpected = sorted(set(sd) - set(reference))
    bad_shape = [k for k in reference if k in sd and tuple(sd[k].shape) != tuple(reference[k].shape)]
    if missing or unexpected or bad_shape:
        raise ValueError(
            f"{path}: keys do not match an R3M {arch} (expected '{R3M_PREFIX}<torchvision {arch} key>' "
            f"inside 'r3m'): {len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected "
            f"(e.g. {unexpected[:3]}), {len(bad_shape)} with wrong shapes (e.g. {bad_shape[:3]}); "
            f"check arch= ('resnet18' | 'resnet34' | 'resnet50')"
        )
    return dict(sd)


class R3MEncoder(nn.Module):
    """R3M-architecture ResNet, weights from a local R3M checkpoint: ``[*B, 3, H, W] -> [*B, D]``.

    Preprocessing follows R3M: ``[0, 1]`` images, optional bilinear resize to ``resize x resize``
    (R3M uses 224), ImageNet normalisation, ResNet, global average pool. ``D`` is 512 (ResNet-18/34)
    or 2048 (ResNet-50), or ``latent_dim`` if a projection is requested (the projection is newly
    initialised; it is not part of R3M).

    Keyword Args:
        checkpoint (path or None): R3M checkpoint to load (see :func:`load_r3m_state_dict`);
            ``None`` leaves the ResNet randomly initialised (for tests or to load later with
            :meth:`load_checkpoint`). Defaults to None.
        arch (str): ``"resnet18"`` | ``"resnet34"`` | ``"resnet50"``. Defaults to ``"resnet18"``.
        resize (int or None): resize inputs to this square size first; ``None`` keeps the input
            size (the ResNet pools globally, so 64x64 / 84x84 work, at lower fidelity to R3M).
            Defaults to 224 (R3M's input size).
        latent_dim (int or None): optional linear projection. Defaults to None.

    Examples:
        >>> enc = R3MEncoder(checkpoint=None, resize=None)
        >>> enc(torch.zeros(2, 4, 3, 64, 64)).shape
        torch.Size([2, 4, 512])
    """

    def __init__(
        self,
        *,
        checkpoint: str | os.PathLike | None = None,
        arch: str = "resnet18",
        resize: int | None = 224,
        latent_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch
        self.resize = resize
        self.norm = _ImageNetNorm(True)
        self.convnet = _torchvision_resnet(arch)
        out = _R3M_ARCHS[arch]
        self.proj = nn.Linear(out, latent_dim) if latent_dim is not None else nn.Identity()
        self.latent_dim = out if latent_dim is None else latent_dim
        if checkpoint is not None:
            self.load_checkpoint(checkpoint)

    def load_checkpoint(self, path: str | os.PathLike) -> "R3MEncoder":
        """Loads the ResNet weights of an R3M checkpoint file (strict); returns ``self``."""
        self.convnet.load_state_dict(load_r3m_state_dict(path, arch=self.arch), strict=True)
        return self

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x, batch = _flatten_images(image, type(self).__name__)
        if self.resize is not None and x.shape[-2:] != (self.resize, self.resize):
            x = F.interpolate(x, size=(self.resize, self.resize), mode="bilinear", align_corners=False)
        return self.proj(self.convnet(self.norm(x))).reshape(*batch, self.latent_dim)


def make_encoder_module(
    encoder: nn.Module,
    *,
    in_key: NestedKey = keys.IMAGE,
    out_key: NestedKey = keys.LATENT,
) -> TensorDictModule:
    """Wraps an encoder (tensors in, tensors out) as a ``TensorDictModule`` ``in_key -> out_key``.

    Args:
        encoder (nn.Module): e.g. :class:`~torchrl_skills.modules.fitvid.FitVidEncoder`,
            :class:`ResNet18Encoder`, :class:`R3MEncoder`.

    Keyword Args:
        in_key (NestedKey): image entry (uint8 or float). Defaults to :data:`keys.IMAGE`.
        out_key (NestedKey): latent entry. Defaults to :data:`keys.LATENT`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules.fitvid import FitVidEncoder, FITVID_PRESETS
        >>> module = make_encoder_module(FitVidEncoder(**FITVID_PRESETS["smoke"]))
        >>> td = TensorDict({keys.IMAGE: torch.zeros(2, 3, 3, 64, 64, dtype=torch.uint8)}, [2, 3])
        >>> module(td)[keys.LATENT].shape
        torch.Size([2, 3, 16])
    """
    if not isinstance(encoder, nn.Module):
        raise TypeError(f"encoder must be an nn.Module, got {type(encoder).__name__}")
    return TensorDictModule(encoder, in_keys=[in_key], out_keys=[out_key])


#: Encoder kinds :func:`make_visual_encoder` builds.
ENCODER_KINDS = ("fitvid", "resnet18", "r3m")


def make_visual_encoder(
    kind: str = "fitvid",
    *,
    preset: str = "cpu",
    image_size: int = 64,
    variational: bool = False,
    latent_dim: int | None = None,
    checkpoint: str | os.PathLike | None = None,
    r3m_arch: str = "resnet18",
    r3m_resize: int | None = 224,
) -> nn.Module:
    """Builds one of Paper B's image encoders; every result has a ``latent_dim`` attribute.

    Keyword Args:
        kind (str): ``"fitvid"`` (pretrained by our objectives, or left random for the random-CNN
            reference), ``"resnet18"`` (torchvision, random init) or ``"r3m"`` (local R3M weights).
        preset (str): ``FITVID_PRESETS`` entry for ``fitvid`` sizes (``"smoke"``, ``"cpu"``, ``"paper"``);
            its ``latent_dim`` is also the default projection size of ``resnet18``.
        image_size (int): square input size (``fitvid`` only; the ResNets pool globally).
        variational (bool): ``fitvid`` only: add the posterior head (beta-VAE / forward prediction).
        latent_dim (int or None): override the latent size (``r3m``: adds a projection).
        checkpoint (path or None): ``r3m`` only: the R3M checkpoint file (required for ``r3m``).
        r3m_arch (str), r3m_resize (int or None): see :class:`R3MEncoder`.

    Examples:
        >>> make_visual_encoder("fitvid", preset="smoke").latent_dim
        16
        >>> make_visual_encoder("resnet18", preset="smoke").latent_dim
        16
    """
    if preset not in FITVID_PRESETS:
        raise ValueError(f"preset={preset!r}; expected one of {sorted(FITVID_PRESETS)}")
    sizes = dict(FITVID_PRESETS[preset])
    if latent_dim is not None:
        sizes["latent_dim"] = latent_dim
    if kind == "fitvid":
        return FitVidEncoder(**sizes, image_size=image_size, variational=variational)
    if variational:
        raise ValueError(f"variational=True is only available for kind='fitvid', got kind={kind!r}")
    if kind == "resnet18":
        return ResNet18Encoder(latent_dim=sizes["latent_dim"])
    if kind == "r3m":
        if checkpoint is None:
            raise ValueError("kind='r3m' needs checkpoint=<path to R3M's model.pt> (nothing is downloaded)")
        return R3MEncoder(checkpoint=checkpoint, arch=r3m_arch, resize=r3m_resize, latent_dim=latent_dim)
    raise ValueError(f"kind={kind!r}; expected one of {ENCODER_KINDS}")


@torch.no_grad()
def precompute_latents(encoder: nn.Module, images: torch.Tensor, *, batch_size: int = 256) -> torch.Tensor:
    """Encodes ``images [N, C, H, W]`` (or ``[*B, C, H, W]``) in eval mode, in chunks; returns ``[*B, D]``.

    For the ``frozen`` mode, where the encoder never changes, this turns BC into training on
    fixed latents. The encoder's train/eval mode is restored afterwards.

    Examples:
        >>> enc = make_visual_encoder("fitvid", preset="smoke")
        >>> precompute_latents(enc, torch.zeros(5, 2, 3, 64, 64, dtype=torch.uint8), batch_size=4).shape
        torch.Size([5, 2, 16])
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    batch = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    was_training = encoder.training
    encoder.eval()
    try:
        out = torch.cat([encoder(flat[i:i + batch_size]) for i in range(0, flat.shape[0], batch_size)])
    finally:
        encoder.train(was_training)
    return out.reshape(*batch, out.shape[-1])
