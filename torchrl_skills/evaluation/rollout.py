"""Closed-loop evaluation of any TorchRL policy in any TorchRL env: success per episode, lengths, frames.

An episode is a success when the env's ``success`` entry is ``True`` at any step up to (and including) the
step where it is first done. Batched envs (``env.batch_size == [B]``, e.g. ``ParallelEnv`` or a vectorised env)
run ``B`` episodes per call to :meth:`~torchrl.envs.EnvBase.rollout`, which stops once all of them are done.

Recurrent policies (the skill actor, the BC LSTM) need their env to carry ``InitTracker()`` and the policy's
``make_tensordict_primer()`` transforms, exactly as for any TorchRL recurrent policy; this module only rolls out.

Frames can be kept for videos: pass ``record_key`` (``"pixels"``, ``keys.IMAGE``, ...) and write them with
:func:`write_gif` or :func:`write_png_strip` (imageio; mp4 needs FFmpeg libraries this machine lacks).

Examples:
    >>> import torch
    >>> from torchrl.envs import ToyVLAEnv
    >>> env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2)
    >>> def oracle(td):  # reads the target action back from the state
    ...     td["action"] = td["observation", "state"][..., 2:4]
    ...     return td
    >>> result = rollout_episodes(env, oracle, 3, max_steps=10, seed=0)
    >>> result.success.tolist(), result.length.tolist()
    ([True, True, True], [2, 2, 2])
    >>> result.success_rate
    1.0
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from torchrl_skills import keys

__all__ = ["RolloutResult", "rollout_episodes", "frames_to_uint8_hwc", "write_gif", "write_png_strip"]

log = logging.getLogger(__name__)


@dataclass
class RolloutResult:
    """Per-episode outcomes of :func:`rollout_episodes`."""

    #: bool [N]: success anywhere in the episode.
    success: torch.Tensor
    #: int64 [N]: steps until the first done (or ``max_steps``).
    length: torch.Tensor
    #: One uint8 [T, H, W, C] array per episode when ``record_key`` was given, else empty.
    frames: list = field(default_factory=list)
    #: The raw rollout tensordicts, one per episode, when ``keep_data=True``.
    data: list = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes."""
        return float(self.success.float().mean()) if self.success.numel() else math.nan

    @property
    def mean_length(self) -> float:
        """Mean episode length in steps."""
        return float(self.length.float().mean()) if self.length.numel() else math.nan

    def as_dict(self) -> dict:
        """``{"success_rate", "mean_length", "num_episodes"}``."""
        return {"success_rate": self.success_rate, "mean_length": self.mean_length, "num_episodes": int(self.success.numel())}


def _flag(td: TensorDictBase, key, shape) -> torch.Tensor:
    """``("next", key)`` (or the root entry) as a bool tensor of ``shape`` (batch + time), False if absent."""
    for k in (("next",) + (key if isinstance(key, tuple) else (key,)), key):
        value = td.get(k, None)
        if value is not None:
            value = value.bool()
            while value.ndim > len(shape):
                value = value.any(-1)
            return value
    return torch.zeros(shape, dtype=torch.bool)


def rollout_episodes(
    env,
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    num_episodes: int,
    *,
    max_steps: int = 1000,
    seed: int | None = None,
    record_key=None,
    deterministic: bool = True,
    success_key=keys.SUCCESS,
    keep_data: bool = False,
    progress_bar: bool = False,
) -> RolloutResult:
    """Run ``num_episodes`` closed-loop episodes of ``policy`` in ``env``.

    Args:
        env: a TorchRL env, unbatched or with a 1-d batch (several episodes per call).
        policy: a callable/TensorDictModule writing ``action``; ``None`` takes random actions.
        num_episodes: how many episodes to run (a batched env runs ``ceil(N / B)`` rounds and keeps the first N).

    Keyword Args:
        max_steps: step limit per episode (the env's own truncation also ends it).
        seed: seeds the env once before the first episode (``env.set_seed``); ``None`` leaves it as is.
        record_key: an image entry to keep per episode (uint8 CHW/HWC or float [0, 1]), e.g. ``"pixels"``.
        deterministic: act with ``InteractionType.DETERMINISTIC`` (mode/mean) instead of sampling.
        success_key: the success flag; an env without it only ever reports failures.
        keep_data: also keep each episode's tensordict (trimmed at its first done).
        progress_bar: show a progress bar over rounds.

    Returns:
        :class:`RolloutResult`.

    Raises:
        ValueError: ``num_episodes`` or ``max_steps`` < 1, or an env with more than one batch dimension.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    batch = tuple(env.batch_size)
    if len(batch) > 1:
        raise ValueError(f"rollout_episodes supports envs with at most one batch dim, got batch_size={list(batch)}")
    width = batch[0] if batch else 1
    rounds = math.ceil(num_episodes / width)
    if seed is not None:
        env.set_seed(seed)
    was_training = getattr(policy, "training", None)
    if isinstance(policy, torch.nn.Module):
        policy.eval()
    successes, lengths, frames, data = [], [], [], []
    interaction = InteractionType.DETERMINISTIC if deterministic else InteractionType.RANDOM
    from torchrl_skills.utils.run import progress

    try:
        with torch.no_grad(), set_interaction_type(interaction):
            for _ in progress(range(rounds), desc="rollouts", disable=None if progress_bar else True):
                td = env.rollout(
                    max_steps,
                    policy,
                    break_when_any_done=not batch,
                    break_when_all_done=bool(batch),
                    auto_cast_to_device=True,
                )
                if not batch:
                    td = td.unsqueeze(0)
                shape = td.shape  # [B, T]
                done = _flag(td, keys.DONE, shape)
                success = _flag(td, success_key, shape)
                for b in range(shape[0]):
                    hits = done[b].nonzero()
                    length = int(hits[0]) + 1 if hits.numel() else shape[1]
                    successes.append(bool(success[b, :length].any()))
                    lengths.append(length)
                    if record_key is not None:
                        frames.append(frames_to_uint8_hwc(td[b, :length].get(record_key)))
                    if keep_data:
                        data.append(td[b, :length].clone())
    finally:
        if isinstance(policy, torch.nn.Module) and was_training:
            policy.train()
    n = num_episodes
    return RolloutResult(
        success=torch.tensor(successes[:n], dtype=torch.bool),
        length=torch.tensor(lengths[:n], dtype=torch.int64),
        frames=frames[:n],
        data=data[:n],
    )


def frames_to_uint8_hwc(frames) -> np.ndarray:
    """[T, C, H, W] or [T, H, W, C] frames (uint8, or float in [0, 1]) → uint8 numpy [T, H, W, C].

    Examples:
        >>> frames_to_uint8_hwc(torch.zeros(5, 3, 8, 6)).shape
        (5, 8, 6, 3)
        >>> frames_to_uint8_hwc(torch.ones(5, 8, 6, 3)).dtype
        dtype('uint8')
    """
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if arr.ndim != 4:
        raise ValueError(f"frames must be [T, C, H, W] or [T, H, W, C], got shape {arr.shape}")
    if arr.shape[1] in (1, 3) and arr.shape[-1] not in (1, 3):
        arr = arr.transpose(0, 2, 3, 1)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr.astype(np.float32), 0.0, 1.0) * 255).round().astype(np.uint8)
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return np.ascontiguousarray(arr)


def _atomic_write(path, write):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    write(tmp)
    os.replace(tmp, path)
    return path


def write_gif(frames, path: str | os.PathLike, *, fps: int = 10) -> Path:
    """Write frames ([T, C, H, W] or [T, H, W, C]) as an animated GIF with imageio (atomically)."""
    import imageio.v2 as imageio

    arr = frames_to_uint8_hwc(frames)
    return _atomic_write(path, lambda p: imageio.mimsave(p, list(arr), duration=1.0 / fps, loop=0))


def write_png_strip(frames, path: str | os.PathLike, *, num: int = 8, indices: Sequence[int] | None = None) -> Path:
    """Write ``num`` evenly spaced frames (or those at ``indices``) side by side as one PNG (atomically)."""
    import imageio.v2 as imageio

    arr = frames_to_uint8_hwc(frames)
    if indices is None:
        indices = np.linspace(0, len(arr) - 1, num=min(num, len(arr))).round().astype(int)
    strip = np.concatenate([arr[i] for i in indices], axis=1)
    return _atomic_write(path, lambda p: imageio.imwrite(p, strip, format="png"))
