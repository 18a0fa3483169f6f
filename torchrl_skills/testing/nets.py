"""Tiny skill-model configs and synthetic padded batches for tests (no simulator).

Examples:
    >>> from torchrl_skills import keys
    >>> td = tiny_skill_batch(batch=3, time=6)
    >>> td.batch_size, td[keys.IMAGE].dtype, td[keys.MASK].shape
    (torch.Size([3, 6]), torch.uint8, torch.Size([3, 6]))
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict

from torchrl_skills import keys

__all__ = ["tiny_skill_config", "tiny_skill_batch"]


def tiny_skill_config(**overrides):
    """A :class:`~torchrl_skills.modules.skills.SkillModelConfig` small enough for unit tests.

    One 16×16 camera with the small conv encoder, 9-d proprio, a learned embedding of 3 task ids, K = 4,
    Z = 2, widths of 16, DEPS's Markov π^A (the variant with a compressed state c that many tests inspect; pass
    ``subpolicy="lstm"`` for the library's default).

    Examples:
        >>> tiny_skill_config(num_skills=3).num_skills
        3
    """
    from torchrl_skills.modules.skills import SkillModelConfig

    kw = dict(
        num_skills=4, param_dim=2, image_keys=(keys.IMAGE,), camera="conv", camera_dim=8, state_dim=9,
        num_tasks=3, task_embed_dim=4, q_hidden=16, q_layers=1, q_head_hidden=(16,), prior_hidden=16,
        prior_layers=1, prior_head_hidden=(16,), lstm_hidden=16, subpolicy_mlp=(16,), n_components=2,
        subpolicy="markov",
    )
    kw.update(overrides)
    return SkillModelConfig(**kw)


def tiny_skill_batch(
    batch: int = 3,
    time: int = 6,
    *,
    config=None,
    lengths: Sequence[int] | None = None,
    image_size: int = 16,
    seed: int = 0,
) -> TensorDict:
    """A right-padded ``[batch, time]`` demo batch with the keys the skill model reads.

    Entries: each ``config.image_keys`` (uint8 CHW), ``keys.STATE``, ``keys.OBJECT_STATE`` /
    ``keys.TASK_EMBEDDING`` / ``keys.TASK_ID`` as the config needs, ``keys.ACTION`` (6 arm dims in [-1, 1] +
    gripper in {-1, +1}), ``keys.MASK`` (valid prefix of ``lengths``; default: full, last row shorter) and
    ``keys.IS_INIT``.
    """
    if config is None:
        config = tiny_skill_config()
    g = torch.Generator().manual_seed(seed)
    if lengths is None:
        lengths = [time] * batch
        if batch > 1:
            lengths[-1] = max(1, time - 2)
    if len(lengths) != batch or max(lengths) > time or min(lengths) < 1:
        raise ValueError(f"tiny_skill_batch: lengths {list(lengths)} must be {batch} values in [1, {time}].")
    mask = torch.arange(time).unsqueeze(0) < torch.tensor(list(lengths)).unsqueeze(-1)
    data = {}
    for key in config.image_keys:
        data[key] = torch.randint(0, 256, (batch, time, 3, image_size, image_size), generator=g, dtype=torch.uint8)
    data[keys.STATE] = torch.randn(batch, time, config.state_dim, generator=g)
    if config.object_state_dim:
        data[keys.OBJECT_STATE] = torch.randn(batch, time, config.object_state_dim, generator=g)
    if config.task_embedding_dim:
        data[keys.TASK_EMBEDDING] = torch.randn(batch, 1, config.task_embedding_dim, generator=g).expand(
            batch, time, config.task_embedding_dim).clone()
    if config.num_tasks:
        data[keys.TASK_ID] = torch.randint(0, config.num_tasks, (batch, 1, 1), generator=g).expand(batch, time, 1).clone()
    arm = torch.rand(batch, time, config.arm_dim, generator=g) * 2 - 1
    parts = [arm]
    if config.gripper:
        parts.append(torch.randint(0, 2, (batch, time, 1), generator=g).float() * 2 - 1)
    data[keys.ACTION] = torch.cat(parts, -1)
    data[keys.MASK] = mask
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, 0] = True
    data[keys.IS_INIT] = is_init
    return TensorDict(data, batch_size=[batch, time])
