"""Integrity checks of demo datasets: every leaf against the metadata, per-leaf checksums, free disk space.

A dataset's ``metadata.json`` lists the schema (every leaf's per-step shape and dtype) and the episode table. The
on-disk leaves are ``<dir>/<key path>.memmap`` files written by :meth:`tensordict.TensorDict.memmap`. Three
failure modes of the memmap format are silent unless checked *before* loading:

* a deleted leaf file: ``TensorDict.load_memmap`` drops the key without a word;
* a truncated leaf: ``load_memmap`` re-extends the file with zeros, so the missing data reads as zeros;
* edited episode lengths: the episodes no longer line up with the stored ``episode`` column.

:func:`check_leaves` (sizes, before loading) and :func:`check_loaded` (keys, dtypes, shapes, episode alignment,
after loading) catch them; :meth:`~torchrl_skills.data.DemoDataset.open` and the writer's consolidation call both.
Silent *content* corruption (flipped bytes) is found by :func:`verify`, which compares the per-leaf checksums that
:meth:`~torchrl_skills.data.DemoWriter.close` stores (xxh3-64). On a 1 GB dataset here
(``benchmarks/bench_checksums.py``, files in the page cache, load average 3) xxh3 hashed 1.85 GB/s against 1.07
for crc32 and 0.81 for sha256; ``verify()`` took 0.57 s and the checksums about 11 % of ``close()`` (4.8 s; estimated
from the hash rate).
Opening (10 ms) and sampling never hash.

Examples:
    >>> import tempfile
    >>> from torchrl_skills.testing import make_dataset
    >>> ds = make_dataset(tempfile.mkdtemp() + "/demos", num_episodes=3)
    >>> report = verify(ds.root)
    >>> report["ok"], report["leaves"] == len(ds.metadata["schema"])
    (True, True)
"""
from __future__ import annotations

import errno
import logging
import math
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from torchrl_skills import keys
from torchrl_skills.data.format import CHUNKS_DIR, METADATA_FILE, STORAGE_DIR, read_metadata, write_json_atomic
from torchrl_skills.data.format import key_str as _key_str

if TYPE_CHECKING:  # pragma: no cover
    from tensordict import TensorDict

__all__ = ["leaf_path", "leaf_nbytes", "check_leaves", "check_loaded", "load_checked", "checksum_file", "storage_checksums",
           "add_checksums", "open_storage",
           "verify", "check_free_space", "CHECKSUM_ALGORITHM"]

logger = logging.getLogger(__name__)

#: the hash of the per-leaf checksums (metadata ``checksums``)
CHECKSUM_ALGORITHM = "xxh3_64"
_READ = 64 << 20


def leaf_path(directory: str | os.PathLike, key: str) -> Path:
    """The memmap file of leaf ``key`` ("next.observation.state") under a TensorDict memmap ``directory``."""
    *parents, name = key.split(".")
    return Path(directory).joinpath(*parents, name + ".memmap")


def _dtype(name: str) -> torch.dtype:
    dtype = getattr(torch, name, None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"unknown dtype {name!r} in the dataset schema")
    return dtype


def leaf_nbytes(spec: dict, num_steps: int) -> int:
    """Bytes of a leaf of schema entry ``spec`` ({"shape": [...], "dtype": "float32"}) over ``num_steps`` steps."""
    itemsize = torch.empty((), dtype=_dtype(spec["dtype"])).element_size()
    return int(num_steps) * math.prod(spec["shape"]) * itemsize


def check_leaves(directory: str | os.PathLike, schema: dict, num_steps: int, *, what: str = "dataset") -> None:
    """Check that every leaf of ``schema`` is on disk under ``directory`` with the bytes of ``num_steps`` steps.

    Call it *before* ``TensorDict.load_memmap``, which would re-extend a short file with zeros.

    Raises:
        ValueError: a missing leaf file, or one whose size is not the schema's (names the file, both sizes and the fix).
    """
    directory = Path(directory)
    for key, spec in schema.items():
        path = leaf_path(directory, key)
        expected = leaf_nbytes(spec, num_steps)
        if not path.is_file():
            raise ValueError(
                f"{what} {directory}: leaf {key!r} is missing ({path} not found; the metadata's schema lists it with "
                f"shape {spec['shape']} {spec['dtype']} for {num_steps} steps). The data is incomplete: restore the "
                "file from a backup or rebuild the dataset"
            )
        size = path.stat().st_size
        if size != expected:
            state = "truncated" if size < expected else "longer than the schema says"
            raise ValueError(
                f"{what} {directory}: leaf {key!r} is {state}: {path} holds {size} bytes, expected {expected} "
                f"({num_steps} steps x {spec['shape']} {spec['dtype']}). Restore the file from a backup or rebuild "
                "the dataset"
            )


def check_loaded(td, schema: dict, *, what: str = "dataset", directory=None, episodes: list | None = None) -> None:
    """Check a loaded memmap TensorDict against ``schema`` (keys, dtypes, shapes) and, given ``episodes``, that
    the stored ``episode`` column lines up with the episode table's lengths.

    Raises:
        ValueError: the first mismatch, named.
    """
    where = f"{what} {directory}" if directory is not None else what
    found = {_key_str(k): v for k, v in td.items(include_nested=True, leaves_only=True)}
    missing, extra = sorted(set(schema) - set(found)), sorted(set(found) - set(schema))
    if missing or extra:
        raise ValueError(f"{where}: leaves differ from the metadata's schema: missing {missing}, unexpected {extra}")
    for key, spec in schema.items():
        v = found[key]
        if list(v.shape[1:]) != list(spec["shape"]) or str(v.dtype).replace("torch.", "") != spec["dtype"]:
            raise ValueError(f"{where}: leaf {key!r} is {list(v.shape[1:])} {v.dtype}; the schema says "
                             f"{spec['shape']} {spec['dtype']}")
    if episodes is not None and _key_str(keys.EPISODE) in found:
        lengths = torch.tensor([e["length"] for e in episodes], dtype=torch.int64)
        ids = torch.tensor([e["episode"] for e in episodes], dtype=torch.int64)
        if int(lengths.sum()) != td.batch_size[0]:
            raise ValueError(f"{where}: the episode table's lengths sum to {int(lengths.sum())} steps, the storage "
                             f"holds {td.batch_size[0]}; the metadata was edited or the data is corrupted")
        stored = torch.as_tensor(found[_key_str(keys.EPISODE)]).reshape(-1)
        expected = torch.repeat_interleave(ids, lengths)
        bad = (stored != expected).nonzero()
        if bad.numel():
            step = int(bad[0])
            raise ValueError(
                f"{where}: step {step} belongs to episode {int(stored[step])} but the episode table puts it in "
                f"episode {int(expected[step])}: the episode lengths in metadata.json do not match the data "
                "(edited metadata?); restore metadata.json or rebuild the dataset"
            )


def load_checked(directory: str | os.PathLike, schema: dict, num_steps: int, *, what: str = "dataset",
                 episodes: list | None = None):
    """``TensorDict.load_memmap(directory)`` between :func:`check_leaves` (before: it zero-fills short files) and
    :func:`check_loaded` (after). ``episodes``: the episode-table entries the directory holds, in order."""
    from tensordict import TensorDict

    check_leaves(directory, schema, num_steps, what=what)
    td = TensorDict.load_memmap(directory)
    check_loaded(td, schema, what=what, directory=directory, episodes=episodes)
    return td


def checksum_file(path: str | os.PathLike) -> str:
    """The xxh3-64 hex digest of a file, read in 64 MB blocks."""
    import xxhash

    h = xxhash.xxh3_64()
    with open(path, "rb") as f:
        while True:
            block = f.read(_READ)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def storage_checksums(directory: str | os.PathLike, schema: dict) -> dict:
    """``{leaf key: digest}`` of every schema leaf under ``directory``."""
    return {key: checksum_file(leaf_path(directory, key)) for key in sorted(schema)}


def open_storage(root: str | os.PathLike, *, allow_incomplete: bool = False) -> tuple[dict, TensorDict]:
    """The metadata and the checked storage of the dataset at ``root`` (what :meth:`DemoDataset.open` serves and
    :func:`verify` checks): every leaf present and of the schema's size, dtype and shape, the episode table lined up.

    A complete dataset's storage is a zero-copy memmap; an incomplete one's complete episodes (``allow_incomplete``)
    are gathered from storage and chunks into memory.

    Raises:
        FileNotFoundError: no dataset at ``root``.
        ValueError: an incomplete dataset without ``allow_incomplete``, or any mismatch (named).
    """
    root = Path(root)
    meta = read_metadata(root)
    episodes = meta["episodes"]
    if not meta.get("complete"):
        if not allow_incomplete:
            raise ValueError(
                f"{root}: dataset is incomplete (its writer was not closed; {len(episodes)} complete episodes "
                "on disk). Resume writing with DemoWriter(root, resume=True) and close() it, or open it with "
                "DemoDataset.open(root, allow_incomplete=True) to read the complete episodes"
            )
        if not episodes:
            raise ValueError(f"{root}: incomplete dataset with no complete episode; nothing to open")
        schema = meta.get("schema") or {}
        stored = [e for e in episodes if not e.get("chunk")]
        old = (load_checked(root / STORAGE_DIR, schema, sum(e["length"] for e in stored), episodes=stored)
               if (root / STORAGE_DIR).is_dir() else None)
        parts = []
        offset = 0
        for e in episodes:
            if e.get("chunk"):
                chunk = load_checked(root / CHUNKS_DIR / f"{e['episode']:08d}", schema, e["length"],
                                     what=f"episode {e['episode']} of", episodes=[e])
                parts.append(chunk.to_tensordict())
            else:
                parts.append(old[offset:offset + e["length"]].to_tensordict())
                offset += e["length"]
        logger.warning("%s: opening an incomplete dataset (%d episodes, loaded in memory)", root, len(episodes))
        return meta, torch.cat(parts, 0)
    if not (root / STORAGE_DIR).is_dir():
        raise ValueError(f"{root}: the metadata says complete but {root / STORAGE_DIR} is missing; the dataset is "
                         "corrupted: restore it from a backup or rebuild it")
    storage = load_checked(root / STORAGE_DIR, meta.get("schema") or {}, meta["num_steps"], episodes=episodes)
    if storage.batch_size[0] != meta["num_steps"]:
        raise ValueError(
            f"{root}: storage holds {storage.batch_size[0]} steps but metadata lists {meta['num_steps']}; "
            "the dataset is corrupted"
        )
    return meta, storage


def _leaf_checksum(root, storage: Path, key: str) -> str:
    """``checksum_file`` of one leaf; a leaf that cannot be read is one line naming it."""
    path = leaf_path(storage, key)
    try:
        return checksum_file(path)
    except OSError as err:
        raise ValueError(f"{root}: leaf {key!r} ({path}) cannot be read: {err.strerror or err}; check the file's "
                         "permissions and the disk, or rebuild the dataset") from None


def verify(root: str | os.PathLike, *, allow_missing_checksums: bool = False) -> dict:
    """Check a complete dataset in full: structure (as ``open`` does) and every leaf's checksum.

    Keyword Args:
        allow_missing_checksums: accept a dataset written before checksums existed with the structural checks only
            (``"checksums": "absent"``) instead of refusing it: its bytes cannot be checked.

    Returns:
        ``{"ok": True, "root", "leaves", "bytes", "seconds", "checksums": "checked" | "absent"}``.

    Raises:
        ValueError: an incomplete dataset, a structural mismatch, a leaf whose checksum differs or that cannot be
            read (named), or no stored checksums (unless ``allow_missing_checksums``; :func:`add_checksums` adds them).
        FileNotFoundError: no dataset at ``root``.
    """
    t0 = time.perf_counter()
    meta, _ = open_storage(root)  # runs check_leaves / check_loaded
    schema = meta["schema"]
    storage = Path(root) / STORAGE_DIR
    nbytes = sum(leaf_path(storage, k).stat().st_size for k in schema)
    stored = meta.get("checksums")
    status = "absent"
    if stored:
        if stored.get("algorithm") != CHECKSUM_ALGORITHM:
            raise ValueError(f"{root}: checksums use {stored.get('algorithm')!r}; this library checks "
                             f"{CHECKSUM_ALGORITHM!r}")
        for key in sorted(schema):
            want = stored["leaves"].get(key)
            got = _leaf_checksum(root, storage, key)
            if want != got:
                raise ValueError(
                    f"{root}: leaf {key!r} ({leaf_path(storage, key)}) has checksum {got}, the metadata records "
                    f"{want}: its content changed after the dataset was written. Restore it from a backup or "
                    "rebuild the dataset"
                )
        status = "checked"
    elif not allow_missing_checksums:
        raise ValueError(f"{root}: the dataset stores no checksums (it was written before they existed), so its "
                         "content cannot be checked. Record the current content as the reference with "
                         f"`torchrl-skills verify --add-checksums {root}` (or add_checksums()), once you trust it")
    return {"ok": True, "root": str(root), "leaves": len(schema), "bytes": nbytes, "episodes": len(meta["episodes"]),
            "steps": meta["num_steps"], "checksums": status, "seconds": time.perf_counter() - t0}


def add_checksums(root: str | os.PathLike) -> dict:
    """Record the per-leaf checksums of a complete dataset that has none (written before they existed), after its
    structural checks; the metadata is rewritten atomically. A dataset that has them is left alone.

    Returns:
        ``{"root", "leaves", "added": bool}``.
    """
    meta, _ = open_storage(root)
    meta = dict(meta)
    if meta.get("checksums"):
        return {"root": str(root), "leaves": len(meta["schema"]), "added": False}
    storage = Path(root) / STORAGE_DIR
    meta["checksums"] = {"algorithm": CHECKSUM_ALGORITHM,
                         "leaves": {k: _leaf_checksum(root, storage, k) for k in sorted(meta["schema"])}}
    write_json_atomic(Path(root) / METADATA_FILE, meta)
    return {"root": str(root), "leaves": len(meta["schema"]), "added": True}


def check_free_space(directory: str | os.PathLike, nbytes: int, *, what: str = "write") -> None:
    """Refuse to start a write of ``nbytes`` into ``directory`` without room for it (plus 1 %, at least 16 MB).

    A memmap write that runs out of disk dies with SIGBUS and no message; checking first turns that into an
    exception.

    Raises:
        OSError: ``errno.ENOSPC``, naming the directory, the bytes needed and the bytes free.
    """
    directory = Path(directory)
    probe = directory
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    need = int(nbytes) + max(16 << 20, int(nbytes) // 100)
    if free < need:
        raise OSError(errno.ENOSPC,
                      f"not enough disk space to {what} in {directory}: needs {need / 1e6:.1f} MB, "
                      f"{free / 1e6:.1f} MB free; free some space or choose another directory")
