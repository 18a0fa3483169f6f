"""Per-step observation encoders for the skill networks (paper A).

* :class:`ResNet18SpatialSoftmax` — LIBERO-style ResNet-18 trunk (stem + layer1 + layer2 of torchvision's
  ``resnet18(weights=None)``; nothing is ever downloaded), optional FiLM from the task embedding after each
  stage, then a spatial softmax and a linear projection to 64 features per camera. ``norm="group"`` swaps every
  BatchNorm for a GroupNorm, as the reference code (DEPS) does.
* :class:`SmallConvEncoder` — a three-layer conv net with a spatial softmax, for CPU runs.
* :class:`MLPEncoder` — for low-dimensional inputs.
* :class:`ObservationEncoder` — the TensorDict edge: maps any list of image keys, the proprio, optional object
  state and the task (a given embedding or a learned ``nn.Embedding`` of the task id) to
  ``keys.FEATURE = cat(camera features, proprio, object state, task)``, for any leading batch dims
  (``[B, T]`` batches are flattened for the CNNs).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Appendix C (LIBERO ResNet-18);
    Liu et al., "LIBERO", NeurIPS 2023 (ResnetEncoder with spatial softmax and FiLM).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.heads import make_mlp
from torchrl_skills.modules.normalization import InputNormalizer

__all__ = [
    "SpatialSoftmax",
    "ResNet18SpatialSoftmax",
    "SmallConvEncoder",
    "MLPEncoder",
    "ObservationEncoder",
    "make_camera_encoder",
]


def _norm_layer(norm: str) -> Callable[[int], nn.Module]:
    if norm == "batch":
        return nn.BatchNorm2d
    if norm == "group":
        return lambda c: nn.GroupNorm(max(1, c // 16), c)
    raise ValueError(f"encoders: norm must be 'batch' or 'group', got {norm!r}.")


class SpatialSoftmax(nn.Module):
    """Spatial softmax: a 1×1 conv to ``num_kp`` maps, softmax over space, expected (x, y) per map.

    Returns ``[N, 2 * num_kp]`` keypoint coordinates in [-1, 1].

    Examples:
        >>> import torch
        >>> SpatialSoftmax(8, num_kp=4)(torch.zeros(2, 8, 5, 6)).shape
        torch.Size([2, 8])
    """

    def __init__(self, in_channels: int, num_kp: int = 32, temperature: float = 1.0, learnable_temperature: bool = False):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, num_kp, kernel_size=1)
        t = torch.tensor(float(temperature))
        if learnable_temperature:
            self.temperature = nn.Parameter(t)
        else:
            self.register_buffer("temperature", t)
        self.num_kp = num_kp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        n, k, h, w = x.shape
        att = F.softmax(x.flatten(2) / self.temperature, dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        ex = (att.sum(2) * xs).sum(-1)
        ey = (att.sum(3) * ys).sum(-1)
        return torch.stack([ex, ey], -1).flatten(1)


class _FiLM(nn.Module):
    def __init__(self, cond_dim: int, channels: int):
        super().__init__()
        self.lin = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.lin.weight)
        nn.init.zeros_(self.lin.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.lin(cond).chunk(2, -1)
        return x * (1 + gamma[..., None, None]) + beta[..., None, None]


class ResNet18SpatialSoftmax(nn.Module):
    """LIBERO-style ResNet-18 trunk (stem + layer1 + layer2, 128 channels at 1/8 resolution) + spatial softmax.

    Keyword Args:
        out_dim (int): output features (LIBERO / DEPS: 64).
        num_kp (int): spatial-softmax keypoints.
        norm (str): ``"batch"`` (torchvision default) or ``"group"`` (GroupNorm with C/16 groups, as DEPS).
        film_dim (int): if > 0, FiLM the outputs of layer1 and layer2 with a condition vector of that size.

    Examples:
        >>> import torch
        >>> enc = ResNet18SpatialSoftmax(out_dim=64, norm="group", film_dim=4)
        >>> enc(torch.rand(2, 3, 64, 64), torch.zeros(2, 4)).shape
        torch.Size([2, 64])
    """

    def __init__(self, *, out_dim: int = 64, num_kp: int = 32, norm: str = "batch", film_dim: int = 0) -> None:
        super().__init__()
        try:
            from torchvision.models import resnet18
        except ImportError as err:  # pragma: no cover - torchvision is a dependency
            raise ImportError(
                "ResNet18SpatialSoftmax needs torchvision: pip install torchvision==0.29.1"
            ) from err
        net = resnet18(weights=None, norm_layer=_norm_layer(norm))
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layer1, self.layer2 = net.layer1, net.layer2
        self.film_dim = film_dim
        if film_dim > 0:
            self.film1, self.film2 = _FiLM(film_dim, 64), _FiLM(film_dim, 128)
        self.pool = SpatialSoftmax(128, num_kp=num_kp)
        self.proj = nn.Linear(2 * num_kp, out_dim)
        self.out_dim = out_dim

    def forward(self, image: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = self.layer1(self.stem(image))
        if self.film_dim > 0:
            if cond is None:
                raise ValueError("ResNet18SpatialSoftmax: built with film_dim > 0 but no condition was passed.")
            x = self.film1(x, cond)
        x = self.layer2(x)
        if self.film_dim > 0:
            x = self.film2(x, cond)
        return self.proj(self.pool(x))


class SmallConvEncoder(nn.Module):
    """Small CPU-friendly conv encoder: 3 strided 3×3 convs (GroupNorm, ReLU) → spatial softmax → linear.

    Keyword Args:
        out_dim (int): output features.
        channels (sequence of int): conv widths.
        num_kp (int): spatial-softmax keypoints.
        film_dim (int): FiLM the last conv block with a condition of that size (0 = off).

    Examples:
        >>> import torch
        >>> SmallConvEncoder(out_dim=16, channels=(8, 8, 8))(torch.rand(3, 3, 32, 32)).shape
        torch.Size([3, 16])
    """

    def __init__(
        self, *, out_dim: int = 64, channels: Sequence[int] = (32, 64, 64), num_kp: int = 16, film_dim: int = 0
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = 3
        for c in channels:
            layers += [nn.Conv2d(last, c, 3, stride=2, padding=1), nn.GroupNorm(max(1, c // 8), c), nn.ReLU()]
            last = c
        self.convs = nn.Sequential(*layers)
        self.film_dim = film_dim
        if film_dim > 0:
            self.film = _FiLM(film_dim, last)
        self.pool = SpatialSoftmax(last, num_kp=num_kp)
        self.proj = nn.Linear(2 * num_kp, out_dim)
        self.out_dim = out_dim

    def forward(self, image: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = self.convs(image)
        if self.film_dim > 0:
            if cond is None:
                raise ValueError("SmallConvEncoder: built with film_dim > 0 but no condition was passed.")
            x = self.film(x, cond)
        return self.proj(self.pool(x))


class MLPEncoder(nn.Module):
    """MLP for state inputs: ``[..., in_dim] → [..., out_dim]`` (ReLU between layers).

    Examples:
        >>> import torch
        >>> MLPEncoder(9, 32, hidden=(64,))(torch.zeros(2, 5, 9)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (256,)) -> None:
        super().__init__()
        self.net = make_mlp(in_dim, out_dim, hidden)
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def make_camera_encoder(kind: str, *, out_dim: int = 64, norm: str = "group", film_dim: int = 0) -> nn.Module:
    """Builds one camera encoder: ``"resnet18"`` (LIBERO-style) or ``"conv"`` (small, for CPU).

    Examples:
        >>> type(make_camera_encoder("conv", out_dim=8)).__name__
        'SmallConvEncoder'
    """
    if kind == "resnet18":
        return ResNet18SpatialSoftmax(out_dim=out_dim, norm=norm, film_dim=film_dim)
    if kind == "conv":
        return SmallConvEncoder(out_dim=out_dim, film_dim=film_dim)
    raise ValueError(f"make_camera_encoder: kind must be 'resnet18' or 'conv', got {kind!r}.")


class ObservationEncoder(TensorDictModuleBase):
    """Per-step feature: ``FEATURE = cat(camera features..., proprio, object state, task)``.

    Works on any leading batch dims (``[B]`` while acting, ``[B, T]`` in training; time is flattened for the
    CNNs). uint8 images are scaled to [0, 1]. The task is either a given embedding (``task_embedding_dim > 0``,
    read from ``keys.TASK_EMBEDDING``) or a learned ``nn.Embedding`` of ``keys.TASK_ID`` (``num_tasks > 0``).

    Args:
        camera_encoders (sequence of nn.Module): one encoder per image key, each mapping
            ``[N, 3, H, W]`` (and, if it has ``film_dim > 0``, the task vector) to ``[N, out_dim]``.

    Keyword Args:
        image_keys (sequence of NestedKey): image entries, one per camera encoder.
        state_dim (int): proprio size (read from ``keys.STATE``; 0 = not used).
        object_state_dim (int): object-state size (``keys.OBJECT_STATE``; 0 = not used).
        task_embedding_dim (int): size of a given task embedding (``keys.TASK_EMBEDDING``; 0 = not used).
        num_tasks (int): if > 0, learn an ``nn.Embedding(num_tasks, task_embed_dim)`` of ``keys.TASK_ID``.
        task_embed_dim (int): size of the learned task embedding.
        normalize (bool): standardise the proprio and the object state per dimension with statistics of the
            training demos (:class:`~torchrl_skills.modules.normalization.InputNormalizer` buffers, set by
            :func:`~torchrl_skills.modules.normalization.fit_input_normalization`; identity until then).

    Keys (change with :meth:`set_keys`): ``images`` (list), ``state``, ``object_state``, ``task_embedding``,
    ``task_id``, ``feature`` (written).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> enc = ObservationEncoder([SmallConvEncoder(out_dim=8, channels=(4, 4))], image_keys=[keys.IMAGE],
        ...                          state_dim=9, num_tasks=3, task_embed_dim=4)
        >>> td = TensorDict({keys.IMAGE: torch.zeros(2, 5, 3, 32, 32, dtype=torch.uint8),
        ...                  keys.STATE: torch.zeros(2, 5, 9), keys.TASK_ID: torch.zeros(2, 5, 1, dtype=torch.long)},
        ...                 batch_size=[2, 5])
        >>> enc(td)[keys.FEATURE].shape, enc.feature_dim
        (torch.Size([2, 5, 21]), 21)
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read/written; ``images`` is a list, one per camera encoder."""

        images: list = dataclasses.field(default_factory=lambda: [keys.IMAGE, keys.WRIST_IMAGE])
        state: object = keys.STATE
        object_state: object = keys.OBJECT_STATE
        task_embedding: object = keys.TASK_EMBEDDING
        task_id: object = keys.TASK_ID
        feature: object = keys.FEATURE

    def __init__(
        self,
        camera_encoders: Sequence[nn.Module] = (),
        *,
        image_keys: Sequence | None = None,
        state_dim: int = 9,
        object_state_dim: int = 0,
        task_embedding_dim: int = 0,
        num_tasks: int = 0,
        task_embed_dim: int = 32,
        normalize: bool = False,
    ) -> None:
        super().__init__()
        self.camera_encoders = nn.ModuleList(camera_encoders)
        image_keys = list(image_keys) if image_keys is not None else [keys.IMAGE, keys.WRIST_IMAGE][: len(self.camera_encoders)]
        if len(image_keys) != len(self.camera_encoders):
            raise ValueError(
                f"ObservationEncoder: got {len(self.camera_encoders)} camera encoders but {len(image_keys)} image keys "
                f"({image_keys}); pass one image key per encoder."
            )
        if task_embedding_dim > 0 and num_tasks > 0:
            raise ValueError(
                "ObservationEncoder: use either a given task embedding (task_embedding_dim > 0) or a learned one "
                f"(num_tasks > 0), not both (got {task_embedding_dim}, {num_tasks})."
            )
        self.state_dim, self.object_state_dim = state_dim, object_state_dim
        self.task_embedding_dim = task_embedding_dim
        self.task_embedding = nn.Embedding(num_tasks, task_embed_dim) if num_tasks > 0 else None
        self.task_dim = task_embedding_dim if task_embedding_dim > 0 else (task_embed_dim if num_tasks > 0 else 0)
        self.camera_dims = [int(getattr(e, "out_dim")) for e in self.camera_encoders]
        self.feature_dim = sum(self.camera_dims) + state_dim + object_state_dim + self.task_dim
        self._tensor_keys = self._AcceptedKeys(images=image_keys)
        self.state_norm = InputNormalizer(state_dim) if normalize and state_dim > 0 else None
        self.object_state_norm = InputNormalizer(object_state_dim) if normalize and object_state_dim > 0 else None
        self._update_keys()

    @property
    def tensor_keys(self) -> "ObservationEncoder._AcceptedKeys":
        return self._tensor_keys

    def _update_keys(self) -> None:
        k = self._tensor_keys
        in_keys = list(k.images)
        if self.state_dim > 0:
            in_keys.append(k.state)
        if self.object_state_dim > 0:
            in_keys.append(k.object_state)
        if self.task_embedding_dim > 0:
            in_keys.append(k.task_embedding)
        if self.task_embedding is not None:
            in_keys.append(k.task_id)
        self.in_keys = in_keys
        self.out_keys = [k.feature]
        if self.state_norm is not None:
            self.state_norm.key = k.state
        if self.object_state_norm is not None:
            self.object_state_norm.key = k.object_state

    def set_keys(self, **kwargs) -> "ObservationEncoder":
        """Changes keys (``images``, ``state``, ``object_state``, ``task_embedding``, ``task_id``, ``feature``)."""
        for name, value in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise KeyError(
                    f"ObservationEncoder.set_keys: unknown key name {name!r}; accepted: "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            if name == "images":
                value = list(value)
                if len(value) != len(self.camera_encoders):
                    raise ValueError(
                        f"ObservationEncoder.set_keys: {len(value)} image keys for {len(self.camera_encoders)} encoders."
                    )
            setattr(self._tensor_keys, name, value)
        self._update_keys()
        return self

    def _get(self, td: TensorDictBase, key, what: str) -> torch.Tensor:
        value = td.get(key, default=None)
        if value is None:
            raise KeyError(
                f"ObservationEncoder: the input has no {what} entry {key!r} (found: {list(td.keys(True, True))[:12]}); "
                "pass the right key with set_keys(...)."
            )
        return value

    def task_vector(self, td: TensorDictBase, batch_shape: torch.Size) -> torch.Tensor | None:
        """The task part of the feature, ``[*batch_shape, task_dim]`` (or None when no task input is used)."""
        k = self._tensor_keys
        if self.task_embedding_dim > 0:
            emb = self._get(td, k.task_embedding, "task embedding").to(torch.get_default_dtype())
            return emb.expand(*batch_shape, emb.shape[-1]) if emb.shape[:-1] != batch_shape else emb
        if self.task_embedding is not None:
            tid = self._get(td, k.task_id, "task id").long()
            if tid.shape != batch_shape:
                tid = tid.reshape(batch_shape)
            return self.task_embedding(tid)
        return None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        parts: list[torch.Tensor] = []
        state = self._get(tensordict, k.state, "proprio") if self.state_dim > 0 else None
        batch_shape = tensordict.batch_size if state is None else state.shape[:-1]
        task = self.task_vector(tensordict, batch_shape)
        for key, enc in zip(k.images, self.camera_encoders):
            img = self._get(tensordict, key, "image")
            if img.dtype == torch.uint8:
                img = img.float().div_(255.0)
            lead = img.shape[:-3]
            flat = img.reshape(-1, *img.shape[-3:])
            if getattr(enc, "film_dim", 0) > 0:
                if task is None:
                    raise ValueError("ObservationEncoder: a camera encoder uses FiLM but no task input is configured.")
                out = enc(flat, task.reshape(-1, task.shape[-1]))
            else:
                out = enc(flat)
            parts.append(out.reshape(*lead, out.shape[-1]))
        if state is not None and state.shape[-1] != self.state_dim:
            raise ValueError(f"ObservationEncoder: {k.state!r} has {state.shape[-1]} dims, the model was built for "
                             f"state_dim={self.state_dim}; build it with the env's state size")
        if state is not None:
            state = state.to(parts[0].dtype if parts else torch.get_default_dtype())
            parts.append(self.state_norm(state) if self.state_norm is not None else state)
        if self.object_state_dim > 0:
            obj = self._get(tensordict, k.object_state, "object state")
            if obj.shape[-1] != self.object_state_dim:
                raise ValueError(
                    f"ObservationEncoder: {k.object_state!r} has {obj.shape[-1]} dims, the model was built for "
                    f"{self.object_state_dim}. Pad the env's object state as the training demos were "
                    f"(env.append_transform(PadObservation({k.object_state!r}, {self.object_state_dim})), from "
                    "torchrl_skills.envs.transforms), or build the model with the env's object_state_dim")
            obj = obj.to(parts[0].dtype if parts else torch.get_default_dtype())
            parts.append(self.object_state_norm(obj) if self.object_state_norm is not None else obj)
        if task is not None:
            parts.append(task)
        if not parts:
            raise ValueError("ObservationEncoder: nothing to encode (no cameras, state, object state or task).")
        tensordict.set(k.feature, torch.cat(parts, -1))
        return tensordict
