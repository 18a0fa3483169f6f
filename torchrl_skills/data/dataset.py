"""Open a demo dataset written by :class:`~torchrl_skills.data.DemoWriter`: splits, subsets and samplers."""
from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import Compose, Transform

from torchrl_skills import keys
from torchrl_skills.data.integrity import open_storage
from torchrl_skills.data.transforms import AttachLanguage

__all__ = ["DemoDataset", "DemoStorage", "EpisodeLoader", "EpisodeSliceSampler"]

logger = logging.getLogger(__name__)


class EpisodeSliceSampler(SliceSampler):
    """A :class:`~torchrl.data.SliceSampler` restricted to a fixed set of episodes given by start row and length.

    The boundaries come from the dataset index instead of a scan of the ``traj_key`` column, so a subset (a split,
    a task filter, the first N demos) is sampled straight from the shared memmap storage without copying it.
    Windows are drawn exactly as SliceSampler draws them (episode uniformly, then a start inside it), and never
    cross an episode boundary.

    Args:
        starts: int64 ``[n]`` first storage row of each episode.
        lengths: int64 ``[n]`` episode lengths.
        **kwargs: passed to SliceSampler (``slice_len``, ``strict_length``, ``output_layout``, ...).
    """

    def __init__(self, starts: torch.Tensor, lengths: torch.Tensor, **kwargs) -> None:
        kwargs.setdefault("traj_key", keys.EPISODE)
        super().__init__(**kwargs)
        starts = torch.as_tensor(starts, dtype=torch.int64).reshape(-1)
        lengths = torch.as_tensor(lengths, dtype=torch.int64).reshape(-1)
        if starts.numel() == 0:
            raise ValueError("EpisodeSliceSampler needs at least one episode")
        self._bounds = (starts.unsqueeze(-1), (starts + lengths - 1).unsqueeze(-1), lengths)

    def _get_stop_and_length(self, storage, fallback=True):
        return self._bounds


def _storage_use_count(t: torch.Tensor) -> int:
    """How many tensors (views included) share ``t``'s memory: torch's own count of its storage's references."""
    return torch._C._storage_Use_Count(t.untyped_storage()._cdata)


class _OutputSlot:
    """One preallocated batch: a single byte block whose typed views are the output leaves.

    Every leaf of a batch gathered into the slot (and every view of one) keeps the block's storage alive, so the
    block's storage use count tells whether any part of the batch is still referenced anywhere.
    """

    def __init__(self, like: TensorDictBase, n: int, pin_memory: bool) -> None:
        leaves = [(k, v) for k, v in like.items(True, True) if isinstance(v, torch.Tensor)]
        offsets, total = [], 0
        for _, v in leaves:
            total = -(-total // 64) * 64  # 64-byte aligned leaves
            offsets.append(total)
            total += n * v[0].numel() * v.element_size()
        self.block = torch.empty(max(total, 1), dtype=torch.uint8, pin_memory=pin_memory)
        self.out = TensorDict(batch_size=[n])
        for (k, v), off in zip(leaves, offsets):
            nbytes = n * v[0].numel() * v.element_size()
            self.out.set(k, self.block[off:off + nbytes].view(v.dtype).view(n, *v.shape[1:]))
        self.n = n
        self.event = None  # CUDA event recorded after the last device copy out of this (pinned) block
        self.idle_count = _storage_use_count(self.block)

    def is_free(self) -> bool:
        return _storage_use_count(self.block) == self.idle_count


class DemoStorage(TensorStorage):
    """A read-only :class:`~torchrl.data.TensorStorage` over a (memmap) TensorDict with a faster gather.

    Sampled indices are gathered with one ``torch.index_select`` per entry on plain tensor views of the memory map
    (zero-copy), which copies whole rows; TensorDict's advanced indexing of ``MemoryMappedTensor`` leaves with a
    ``[B, L]`` index is about 2x slower for pixel rows.

    With ``reuse_buffers=True`` (what :meth:`DemoDataset.window_buffer` uses) the gather writes into a small pool
    of preallocated output blocks instead of fresh tensors. A fresh ~70 MB pixel batch is served by ``mmap`` and
    page-faulted in on every sample, which is most of the sampling time; a reused block is already resident.
    **A returned batch is never overwritten while it is referenced**: a block is reused only when no tensor, view,
    NumPy array or autograd-saved tensor of the batch gathered into it is alive anymore (torch's storage use
    count). Keeping a batch, or one leaf of it, therefore keeps it valid, at the cost of one more block in the pool;
    when all ``max_buffers`` blocks are in use the batch is allocated fresh, as without reuse. A training loop
    (``batch = rb.sample()`` then the step) cycles through two blocks. The values are identical either way.

    Args:
        storage: the dataset's TensorDict ``[N]`` (memmap leaves).

    Keyword Args:
        reuse_buffers: gather into the pool of reusable blocks (default False for the bare storage; True in
            :meth:`DemoDataset.window_buffer`).
        max_buffers: the most blocks kept in the pool.
        pin_memory: allocate the blocks in page-locked memory, for asynchronous copies to a GPU. A block copied to
            the GPU by :meth:`DemoDataset.window_buffer`'s device transform is reused only once that copy has
            finished (a CUDA event per block).
        **kwargs: passed to TensorStorage.
    """

    def __init__(self, storage: TensorDictBase, *, reuse_buffers: bool = False, max_buffers: int = 2,
                 pin_memory: bool = False, **kwargs) -> None:
        plain = storage.apply(lambda x: x.as_subclass(torch.Tensor) if isinstance(x, torch.Tensor) else x)
        super().__init__(plain, **kwargs)
        if not isinstance(max_buffers, int) or max_buffers < 1:
            raise ValueError(f"max_buffers must be a positive int, got {max_buffers!r}")
        if reuse_buffers and not hasattr(torch._C, "_storage_Use_Count"):
            logger.info("DemoStorage: this torch cannot count storage references; output buffers are not reused")
            reuse_buffers = False
        self.reuse_buffers = reuse_buffers
        self.max_buffers = max_buffers
        self.pin_memory = pin_memory
        self._slots: list[_OutputSlot] = []
        self._slots_lock = threading.Lock()

    def _claim(self, n: int) -> TensorDictBase | None:
        """Views of a free pooled block for ``n`` rows (a new block while the pool has room), or None."""
        with self._slots_lock:
            self._slots = [s for s in self._slots if s.n == n]  # a new batch size retires the old blocks
            slot = next((s for s in self._slots if s.is_free()), None)
            if slot is None:
                if len(self._slots) >= self.max_buffers:
                    return None
                slot = _OutputSlot(self._storage[:1], n, self.pin_memory)
                self._slots.append(slot)
            if slot.event is not None:
                slot.event.synchronize()  # the last asynchronous copy out of this block has finished
                slot.event = None
            return slot.out.apply(lambda b: b.view(b.shape))  # new views: the block is in use from here on

    def _record_copy(self, batch: TensorDictBase) -> None:
        """Record a CUDA event after ``batch`` (gathered into a pooled block) was queued for a device copy."""
        ptrs = {v.untyped_storage().data_ptr() for v in batch.values(True, True) if isinstance(v, torch.Tensor)}
        with self._slots_lock:
            for slot in self._slots:
                if slot.block.untyped_storage().data_ptr() in ptrs:
                    slot.event = torch.cuda.Event()
                    slot.event.record()

    def get(self, index):  # noqa: D102
        if isinstance(index, tuple) and len(index) == 1:
            index = index[0]  # SliceSampler's batch_time layout hands one index tensor per storage dim
        if isinstance(index, torch.Tensor) and not index.dtype == torch.bool and index.ndim >= 1:
            flat = index.reshape(-1).to(torch.long)
            shape = index.shape
            out = self._claim(flat.numel()) if self.reuse_buffers else None
            if out is None:
                return self._storage.apply(lambda x: torch.index_select(x, 0, flat).unflatten(0, shape),
                                           batch_size=shape)
            return self._storage.apply(lambda x, buf: torch.index_select(x, 0, flat, out=buf).unflatten(0, shape),
                                       out, batch_size=shape)
        return super().get(index)

    def set(self, *args, **kwargs):  # noqa: D102
        raise ValueError("DemoStorage is read-only (it maps a demo dataset on disk); write demos with DemoWriter")


class _PinnedDeviceCast(Transform):
    """Copy a batch gathered into a pinned pooled block to ``device`` asynchronously, and mark the block busy
    until the copy has run (so the next batch cannot overwrite memory the copy still reads)."""

    def __init__(self, device: torch.device, storage: DemoStorage) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.device = device
        self._demo_storage = storage

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # noqa: D102
        out = tensordict.to(self.device, non_blocking=True)
        self._demo_storage._record_copy(tensordict)
        return out


class _EnsureMask(Transform):
    """Add an all-True ``keys.MASK`` when the sampler wrote none (``strict_length=True`` windows are all full)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[keys.MASK])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # noqa: D102
        if keys.MASK not in tensordict.keys(True):
            tensordict.set(keys.MASK, torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device))
        return tensordict


class EpisodeLoader:
    """Iterate over whole episodes in batches, padded to the longest episode of each batch.

    Each batch is a TensorDict ``[B, T_max]`` with every stored entry, ``keys.MASK`` (bool ``[B, T_max]``, False on
    padding; padded steps are zeros except ``keys.TASK_ID``, which repeats the episode's), the stored ``keys.IS_INIT`` (True at t = 0 only) and ``keys.LANGUAGE``.
    Every episode appears exactly once per pass; with ``shuffle=True`` pass ``e`` uses the permutation seeded
    with ``seed + e``, so iteration is reproducible and differs between epochs. The last batch may be smaller
    unless ``drop_last=True``.

    With ``world_size > 1`` (multi-process training, :mod:`torchrl_skills.utils.distributed`) ``batch_size`` is the
    global batch: every rank draws the same permutation, cuts it into global batches and yields only its own
    part of each (:func:`~torchrl_skills.utils.distributed.shard_batches`), so the ranks' episodes are disjoint.

    Built by :meth:`DemoDataset.episode_loader`.
    """

    def __init__(
        self,
        dataset: "DemoDataset",
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        transform: Transform | None = None,
        drop_last: bool = False,
        device: torch.device | str = "cpu",
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if not isinstance(batch_size, int) or batch_size <= 0:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        self.dataset = dataset
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed
        self.transform = transform
        self.drop_last = drop_last
        self.device = torch.device(device)
        self.epoch = 0
        self._language = AttachLanguage(dataset.languages)
        self.set_shard(rank, world_size)

    def set_shard(self, rank: int, world_size: int) -> None:
        """Yield only rank ``rank``'s part of each global batch of ``world_size`` ranks (``0, 1``: everything)."""
        from torchrl_skills.utils.distributed import shard_batches

        if world_size > 1:
            shard_batches([], self.batch_size, rank, world_size)  # checks the rank and batch_size >= world_size
        self.rank, self.world_size = int(rank), int(world_size)

    def __len__(self) -> int:
        n = self.dataset.num_episodes
        if self.world_size > 1:
            return len(self._shard(list(range(n))))
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def _shard(self, order: list[int]) -> list[list[int]]:
        from torchrl_skills.utils.distributed import shard_batches

        if self.drop_last:
            order = order[:len(order) - len(order) % self.batch_size]
        return shard_batches(order, self.batch_size, self.rank, self.world_size)

    def set_epoch(self, epoch: int) -> None:
        """Choose the shuffling of the next pass (e.g. when resuming training at ``epoch``)."""
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[TensorDictBase]:
        n = self.dataset.num_episodes
        if self.shuffle:
            order = torch.randperm(n, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(n)
        self.epoch += 1
        if self.world_size > 1:
            for positions in self._shard(order.tolist()):
                yield self.collate(positions)
            return
        for b in range(len(self)):
            yield self.collate(order[b * self.batch_size:(b + 1) * self.batch_size].tolist())

    def collate(self, positions: Sequence[int]) -> TensorDictBase:
        """The padded batch of the episodes at ``positions`` (indices into ``dataset.episode_ids``)."""
        ds = self.dataset
        starts = ds._starts[positions].tolist()
        lengths = ds._lengths[positions].tolist()
        T = max(lengths)
        B = len(positions)
        first = ds._storage[starts[0]:starts[0] + 1]
        out = first.apply(lambda x: torch.zeros((B, T) + x.shape[1:], dtype=x.dtype), batch_size=[B, T])
        mask = torch.zeros(B, T, dtype=torch.bool)
        task_ids = out.get(keys.TASK_ID, default=None)
        for i, (s, n) in enumerate(zip(starts, lengths)):
            out[i, :n] = ds._storage[s:s + n]
            mask[i, :n] = True
            if task_ids is not None and n < T:
                task_ids[i, n:] = task_ids[i, 0]  # padding keeps the episode's task (and language)
        out.set(keys.MASK, mask)
        out = self._language(out)
        if self.device.type != "cpu":
            out = out.to(self.device, non_blocking=True)
        if self.transform is not None:
            out = self.transform(out)
        return out


class DemoDataset:
    """A demo dataset on disk (or a subset of one): memmap TensorDict, task table, splits and samplers.

    Open with :meth:`open`. Subsets (:meth:`split`, :meth:`filter`, :meth:`first_n`) share the same memmap storage
    and only restrict which episodes the samplers and loaders see; nothing is copied.

    Attributes:
        root: the dataset directory.
        metadata: the dict in ``metadata.json``.

    Examples:
        >>> import tempfile
        >>> from torchrl_skills import keys
        >>> from torchrl_skills.testing import make_dataset
        >>> ds = make_dataset(tempfile.mkdtemp() + "/demos", num_episodes=6, num_tasks=2)
        >>> ds.num_episodes, sorted(ds.tasks)
        (6, [0, 1])
        >>> train, valid = ds.split(valid_fraction=0.34, seed=0)
        >>> train.num_episodes, valid.num_episodes, set(train.episode_ids) & set(valid.episode_ids)
        (4, 2, set())
        >>> batch = train.window_buffer(batch_size=4, slice_len=3).sample()
        >>> batch.batch_size, batch[keys.IMAGE].dtype, batch[keys.MASK].shape
        (torch.Size([4, 3]), torch.uint8, torch.Size([4, 3]))
        >>> batch = next(iter(ds.episode_loader(2, shuffle=False)))
        >>> batch[keys.MASK].shape[0], batch[keys.IS_INIT][:, 0].all().item(), batch[keys.LANGUAGE][1][0]
        (2, True, 'do task 1')
    """

    def __init__(self, root: Path, metadata: dict, storage: TensorDictBase, positions: torch.Tensor | None = None):
        self.root = Path(root)
        self.metadata = metadata
        self._storage = storage
        episodes = metadata["episodes"]
        all_lengths = torch.tensor([e["length"] for e in episodes], dtype=torch.int64)
        all_starts = torch.cumsum(all_lengths, 0) - all_lengths
        if positions is None:
            positions = torch.arange(len(episodes))
        self._positions = torch.as_tensor(positions, dtype=torch.int64)
        self._starts = all_starts[self._positions]
        self._lengths = all_lengths[self._positions]
        self._task_ids = torch.tensor([episodes[i]["task_id"] for i in self._positions.tolist()], dtype=torch.int64)
        self._ids = [episodes[i]["episode"] for i in self._positions.tolist()]

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, root: str | os.PathLike, *, allow_incomplete: bool = False) -> "DemoDataset":
        """Open the dataset at ``root`` (read-only memmap).

        Args:
            root: dataset directory written by :class:`~torchrl_skills.data.DemoWriter`.

        Keyword Args:
            allow_incomplete: open a dataset whose writer was never closed (killed); the complete episodes written
                so far are loaded into memory. Without it such a dataset raises ValueError.

        Raises:
            FileNotFoundError: no dataset at ``root``.
            ValueError: the dataset is incomplete and ``allow_incomplete`` is False, or it has no episodes.
        """
        root = Path(root)
        meta, storage = open_storage(root, allow_incomplete=allow_incomplete)
        return cls(root, meta, storage)

    def _subset(self, mask_or_positions: torch.Tensor) -> "DemoDataset":
        sel = torch.as_tensor(mask_or_positions)
        positions = self._positions[sel] if sel.dtype == torch.bool else self._positions[sel.long()]
        return DemoDataset(self.root, self.metadata, self._storage, positions)

    # ------------------------------------------------------------------ views
    @property
    def num_episodes(self) -> int:
        """Number of episodes in this (sub)set."""
        return len(self._ids)

    @property
    def num_steps(self) -> int:
        """Number of steps in this (sub)set."""
        return int(self._lengths.sum())

    def __len__(self) -> int:
        return self.num_steps

    @property
    def episode_ids(self) -> list[int]:
        """Episode ids of this (sub)set, in storage order."""
        return list(self._ids)

    @property
    def episode_lengths(self) -> list[int]:
        """Episode lengths, aligned with :attr:`episode_ids`."""
        return self._lengths.tolist()

    @property
    def episode_task_ids(self) -> list[int]:
        """Task id of each episode, aligned with :attr:`episode_ids`."""
        return self._task_ids.tolist()

    @property
    def episode_success(self) -> list[bool | None]:
        """Recorded success of each episode, aligned with :attr:`episode_ids`."""
        eps = self.metadata["episodes"]
        return [eps[i]["success"] for i in self._positions.tolist()]

    @property
    def tasks(self) -> dict[int, dict]:
        """The dataset's task table: ``{task_id: {"name": str, "language": str}}`` (all tasks, not only this subset's)."""
        return {t["task_id"]: {"name": t["name"], "language": t["language"]} for t in self.metadata["tasks"]}

    @property
    def languages(self) -> dict[int, str]:
        """``{task_id: instruction}``."""
        return {t["task_id"]: t["language"] for t in self.metadata["tasks"]}

    def task_id(self, task: str | int) -> int:
        """The id of a task given by name (or by id, checked)."""
        for t in self.metadata["tasks"]:
            if t["name"] == task or t["task_id"] == task:
                return t["task_id"]
        names = [t["name"] for t in self.metadata["tasks"]]
        raise KeyError(f"{self.root}: no task {task!r} in the task table (tasks: {names})")

    @property
    def td(self) -> TensorDictBase:
        """The steps of this (sub)set as a TensorDict ``[N]``.

        For the whole dataset (or any subset whose episodes are contiguous on disk) this is a zero-copy memmap view;
        for other subsets the episodes are gathered into memory. Prefer the samplers for large subsets.
        """
        if self.num_episodes == 0:
            return self._storage[:0]
        start = int(self._starts[0])
        stop = int(self._starts[-1] + self._lengths[-1])
        if stop - start == self.num_steps and bool((self._starts[1:] == (self._starts + self._lengths)[:-1]).all()):
            return self._storage[start:stop]
        return torch.cat([self._storage[int(s):int(s + n)] for s, n in zip(self._starts, self._lengths)], 0)

    def episode(self, episode_id: int) -> TensorDictBase:
        """The steps of one episode (by id) as a zero-copy TensorDict ``[T]``."""
        try:
            i = self._ids.index(int(episode_id))
        except ValueError:
            raise KeyError(
                f"{self.root}: episode {episode_id} is not in this dataset (ids {self._ids[:5]}...{self._ids[-3:]})"
            ) from None
        s, n = int(self._starts[i]), int(self._lengths[i])
        return self._storage[s:s + n]

    def content_hash(self) -> str:
        """A short BLAKE2b digest of the whole stored dataset (every leaf's bytes, in sorted key order, and the
        episode boundaries): two datasets with the same digest hold the same demos, bit for bit. It reads the
        whole storage (subsets hash the full dataset they share); the results pages record it.

        Examples:
            >>> import tempfile
            >>> from torchrl_skills.testing import make_dataset
            >>> a = make_dataset(tempfile.mkdtemp() + "/a", 3, image_keys=())
            >>> b = make_dataset(tempfile.mkdtemp() + "/b", 3, image_keys=())
            >>> a.content_hash() == b.content_hash(), len(a.content_hash())
            (True, 16)
        """
        import hashlib

        h = hashlib.blake2b(digest_size=8)
        for key in sorted(self._storage.keys(True, True), key=str):
            value = self._storage.get(key)
            if not isinstance(value, torch.Tensor):
                continue
            h.update(str(key).encode())
            h.update(value.as_subclass(torch.Tensor).contiguous().view(torch.uint8).numpy().tobytes()
                     if value.numel() else b"")
        return h.hexdigest()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(root={str(self.root)!r}, num_episodes={self.num_episodes}, "
                f"num_steps={self.num_steps}, tasks={len(self.metadata['tasks'])})")

    # ------------------------------------------------------------------ subsets
    def split(self, valid_fraction: float = 0.1, seed: int = 0) -> tuple["DemoDataset", "DemoDataset"]:
        """Split by episode into (train, valid), deterministically for a given seed.

        The split is stratified by task: each task contributes ``round(valid_fraction * n_task)`` episodes to valid
        (at least one when ``valid_fraction > 0`` and the task has two or more episodes).
        """
        if not 0.0 <= valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
        gen = torch.Generator().manual_seed(seed)
        valid = torch.zeros(self.num_episodes, dtype=torch.bool)
        for task in sorted(set(self._task_ids.tolist())):
            idx = (self._task_ids == task).nonzero().squeeze(-1)
            n_valid = int(round(valid_fraction * idx.numel()))
            if valid_fraction > 0 and idx.numel() >= 2:
                n_valid = min(max(n_valid, 1), idx.numel() - 1)
            perm = idx[torch.randperm(idx.numel(), generator=gen)]
            valid[perm[:n_valid]] = True
        return self._subset(~valid), self._subset(valid)

    def filter(self, tasks: Sequence[str | int] | None = None, *, success: bool | None = None) -> "DemoDataset":
        """Keep the episodes of the given tasks (names or ids) and/or with the given recorded success."""
        keep = torch.ones(self.num_episodes, dtype=torch.bool)
        if tasks is not None:
            ids = torch.tensor([self.task_id(t) for t in tasks], dtype=torch.int64)
            keep &= torch.isin(self._task_ids, ids)
        if success is not None:
            keep &= torch.tensor([s is not None and bool(s) == success for s in self.episode_success], dtype=torch.bool)
        return self._subset(keep)

    def select(self, episode_ids: Sequence[int]) -> "DemoDataset":
        """The subset holding the given episode ids (kept in storage order)."""
        wanted = torch.as_tensor(list(episode_ids), dtype=torch.int64)
        ids = torch.as_tensor(self._ids, dtype=torch.int64)
        missing = sorted(set(wanted.tolist()) - set(self._ids))
        if missing:
            raise KeyError(f"{self.root}: episodes {missing[:10]} are not in this dataset")
        return self._subset(torch.isin(ids, wanted))

    def first_n(self, n: int, task: str | int | None = None) -> "DemoDataset":
        """The first ``n`` episodes (in write order) of ``task``, or of each task when ``task`` is None.

        This is the downstream few-demo regime (5 / 10 / 25 / 50 / 100 demos): the n-demo set is a prefix of the
        (n+k)-demo set.
        """
        if not isinstance(n, int) or n <= 0:
            raise ValueError(f"n must be a positive int, got {n!r}")
        return self.demo_range(0, n, task)

    def demo_range(self, start: int, stop: int, task: str | int | None = None) -> "DemoDataset":
        """Episodes ``start .. stop - 1`` (in write order) of ``task``, or of each task when ``task`` is None.

        With ``first_n(45)`` for training, ``demo_range(45, 50)`` is the held-out validation set (Paper A's
        LIBERO split: demos 0-44 train, 45-49 validate).

        Raises:
            ValueError: ``0 <= start < stop`` does not hold, or a task has fewer than ``stop`` episodes.
        """
        if not (isinstance(start, int) and isinstance(stop, int) and 0 <= start < stop):
            raise ValueError(f"demo_range needs ints 0 <= start < stop, got start={start!r}, stop={stop!r}")
        tasks = [self.task_id(task)] if task is not None else sorted(set(self._task_ids.tolist()))
        keep = []
        for t in tasks:
            idx = (self._task_ids == t).nonzero().squeeze(-1).tolist()
            if len(idx) < stop:
                name = self.tasks[t]["name"]
                raise ValueError(f"{self.root}: task {name!r} has {len(idx)} episodes here, fewer than n={stop}")
            keep += idx[start:stop]
        return self._subset(torch.tensor(sorted(keep), dtype=torch.int64))

    # ------------------------------------------------------------------ samplers
    def _transform(self, transform: Transform | None, device, storage: DemoStorage | None = None) -> Transform:
        parts = [_EnsureMask(), AttachLanguage(self.languages)]
        device = torch.device(device)
        if device.type == "cuda" and storage is not None and storage.pin_memory:
            parts.append(_PinnedDeviceCast(device, storage))
        elif device.type != "cpu":
            from torchrl.envs.transforms import DeviceCastTransform

            parts.append(DeviceCastTransform(device))
        if transform is not None:
            parts.append(transform)
        return Compose(*parts)

    def window_buffer(
        self,
        batch_size: int,
        slice_len: int,
        *,
        transform: Transform | None = None,
        pad: bool = True,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        prefetch: int | None = None,
        reuse_buffers: bool = True,
    ) -> TensorDictReplayBuffer:
        """A replay buffer that samples ``[batch_size, slice_len]`` windows that never cross an episode boundary.

        Built on ``TensorStorage`` over the memmap and :class:`EpisodeSliceSampler` (a ``SliceSampler`` with
        ``traj_key=keys.EPISODE``, ``output_layout="batch_time"``). Each batch holds the stored entries plus
        ``keys.MASK`` (False on the padding of episodes shorter than ``slice_len``; padded steps repeat the last
        real step), ``keys.LANGUAGE`` and ``keys.TASK_ID``. As TorchRL's sampler does, ``keys.IS_INIT`` is set on
        the first step of every window, and ``("collector", "slice_end")`` marks each window's last valid step (the
        stored ``("next", "truncated")`` is left as on disk).

        Args:
            batch_size: number of windows per batch.
            slice_len: window length.

        Keyword Args:
            transform: applied after sampling (e.g. :func:`~torchrl_skills.data.image_transform`).
            pad: keep episodes shorter than ``slice_len`` (padded + masked). With ``pad=False`` only full windows
                are drawn and shorter episodes are skipped.
            device: where batches go (moved before ``transform`` runs).
            seed: seeds the buffer's generator for reproducible sampling.
            prefetch: number of batches prepared in background threads.
            reuse_buffers: gather each batch into a pool of ``2 + prefetch`` preallocated output blocks
                (:class:`DemoStorage`; page-locked when ``device`` is a GPU) instead of fresh tensors, which saves
                page-faulting ~70 MB per pixel batch (2-3x faster sampling, ``docs/data.md``). A batch is never
                overwritten while any part of it is referenced: a block is reused only after everything gathered
                into it has been released, so keeping a batch keeps it valid (it then costs one more block, or a
                fresh allocation once the pool is full). Values are identical with ``reuse_buffers=False``,
                which allocates fresh tensors every sample.
        """
        if not isinstance(batch_size, int) or batch_size <= 0:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if not isinstance(slice_len, int) or slice_len <= 0:
            raise ValueError(f"slice_len must be a positive int, got {slice_len!r}")
        starts, lengths = self._starts, self._lengths
        if not pad:
            ok = lengths >= slice_len
            if not ok.any():
                raise ValueError(
                    f"{self.root}: no episode has {slice_len} steps (longest: {int(lengths.max())}); "
                    "use pad=True or a shorter slice_len"
                )
            starts, lengths = starts[ok], lengths[ok]
        sampler = EpisodeSliceSampler(
            starts, lengths, slice_len=slice_len, strict_length=not pad, output_layout="batch_time",
            traj_key=keys.EPISODE,
        )
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        pin = reuse_buffers and torch.device(device).type == "cuda"
        storage = DemoStorage(self._storage, reuse_buffers=reuse_buffers, max_buffers=2 + (prefetch or 0),
                              pin_memory=pin)
        return TensorDictReplayBuffer(
            storage=storage,
            sampler=sampler,
            batch_size=batch_size * slice_len,
            transform=self._transform(transform, device, storage),
            generator=generator,
            prefetch=prefetch,
        )

    def episode_loader(self, batch_size: int, **kwargs) -> EpisodeLoader:
        """Whole episodes, each once per pass, padded to the longest in the batch.

        Keyword arguments (``shuffle``, ``seed``, ``transform``, ``drop_last``, ``device``) and their defaults
        are :class:`EpisodeLoader`'s.
        """
        return EpisodeLoader(self, batch_size, **kwargs)
