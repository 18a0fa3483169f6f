"""Write demonstrations to disk as a TorchRL dataset, one episode at a time, crash-safe.

On-disk layout of a dataset directory (see ``docs/data.md``)::

    <root>/metadata.json     JSON, written atomically: caller metadata, versions, task table, episodes, completeness
    <root>/storage/          TensorDict.memmap of all steps, batch [N] (present once the writer was closed)
    <root>/chunks/<id>/      one TensorDict.memmap per episode, only while a writer is open (or was killed)

The stored TensorDict follows TorchRL's TED layout: root observations/action/done flags at step ``t`` and
``("next", ...)`` with reward, done flags and the *non-pixel* next observations. Pixels are stored once, at the root:
``("next", <pixels>)`` entries (uint8 tensors with at least 4 dims) are dropped on write, since
``("next", pixels)[t] == pixels[t + 1]`` inside an episode.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase

from torchrl_skills import keys
# the format's names live in data.format; they stay importable from here
from torchrl_skills.data.format import (  # noqa: F401
    CHUNKS_DIR, FORMAT_NAME, FORMAT_VERSION, METADATA_FILE, RESERVED_METADATA, STORAGE_DIR, _key_str, _now, _versions,
    read_metadata, write_json_atomic,
)
from torchrl_skills.data.integrity import (CHECKSUM_ALGORITHM, check_free_space, leaf_nbytes, load_checked,
                                           storage_checksums)

__all__ = ["DemoWriter", "METADATA_FILE", "FORMAT_NAME", "FORMAT_VERSION", "read_metadata"]

logger = logging.getLogger(__name__)

def _schema(td: TensorDictBase) -> dict:
    return {
        _key_str(k): {"shape": list(v.shape[1:]), "dtype": str(v.dtype).replace("torch.", "")}
        for k, v in sorted(td.items(include_nested=True, leaves_only=True), key=lambda kv: _key_str(kv[0]))
    }


def _first_language(td: TensorDictBase) -> str | None:
    value = td.get(keys.LANGUAGE, default=None)
    if value is None:
        return None
    if isinstance(value, (NonTensorData, NonTensorStack)):
        value = value.tolist() if isinstance(value, NonTensorStack) else value.data
    while isinstance(value, (list, tuple)) and value:
        value = value[0]
    return value if isinstance(value, str) else None


class DemoWriter:
    """Append episodes to an on-disk demo dataset; ``close()`` consolidates them into one memmap storage.

    Each episode is written as its own memmap TensorDict under ``<root>/chunks`` (to a temporary folder, then
    renamed) and recorded in ``metadata.json`` (rewritten atomically) only once fully on disk. ``close()`` copies
    all episodes into ``<root>/storage`` (batch ``[N]``, episodes contiguous and in id order), removes the chunks
    and marks the dataset complete. A writer that is killed leaves ``complete: false``: opening the dataset then
    raises unless ``allow_incomplete=True``, and ``DemoWriter(root, resume=True)`` continues after the last complete
    episode. Resuming a complete dataset appends to it.

    The writer adds per step: ``keys.EPISODE`` (int64 ``[T]``), ``keys.IS_INIT`` (bool ``[T, 1]``, True at t = 0),
    ``keys.STEP`` (int64 ``[T, 1]``) and ``keys.TASK_ID`` (int64 ``[T, 1]``, from the dataset's task table). It drops
    non-tensor entries (the language goes to the task table) and ``("next", pixels)`` (see the module docstring).
    A missing ``("next", "done")`` is filled with True at the last step, a missing root ``"done"`` with False.

    Args:
        root: dataset directory (created).

    Keyword Args:
        metadata: JSON-serialisable dict stored as is in ``metadata.json`` (env, robot, cameras, noise, ...).
            torch / torchrl / tensordict versions are added under ``"versions"``.
        resume: continue a dataset that already exists at ``root``. Without it, an existing dataset raises.
        max_steps: optional cap on the total number of steps; an episode that would exceed it raises ValueError
            before anything is written.

    Examples:
        >>> import tempfile
        >>> from torchrl_skills import keys
        >>> from torchrl_skills.testing import make_episode
        >>> root = tempfile.mkdtemp() + "/demos"
        >>> with DemoWriter(root, metadata={"env": "Lift"}) as writer:
        ...     writer.add_episode(make_episode(5, seed=0), task="lift", language="lift the cube")
        ...     writer.add_episode(make_episode(7, seed=1), task="lift")
        0
        1
        >>> from torchrl_skills.data import DemoDataset
        >>> ds = DemoDataset.open(root)
        >>> ds.td.batch_size, ds.td[keys.EPISODE].tolist()[4:6], ds.td[keys.IS_INIT][5].item()
        (torch.Size([12]), [0, 1], True)
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        metadata: Mapping[str, Any] | None = None,
        resume: bool = False,
        max_steps: int | None = None,
    ) -> None:
        self.root = Path(root)
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps <= 0):
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
        metadata = dict(metadata or {})
        clash = sorted(set(metadata) & set(RESERVED_METADATA))
        if clash:
            raise ValueError(f"metadata keys {clash} are reserved by the dataset format; rename them")
        try:
            json.dumps(metadata)
        except TypeError as err:
            raise TypeError(f"metadata must be JSON-serialisable: {err}") from err
        self._closed = False
        exists = (self.root / METADATA_FILE).is_file()
        if exists and not resume:
            raise ValueError(
                f"{self.root}: a demo dataset already exists here; pass resume=True to append to it, "
                "or choose another root"
            )
        if exists:
            self._meta = read_metadata(self.root)
            self._meta.update(metadata)
            if max_steps is not None:
                self._meta["max_steps"] = max_steps
            self._meta["complete"] = False
            self._meta["closed"] = None
            self._cleanup_partial()
            logger.info("resuming %s after %d episodes", self.root, len(self._meta["episodes"]))
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise ValueError(f"{self.root}: directory exists, is not empty and holds no {METADATA_FILE}")
            self.root.mkdir(parents=True, exist_ok=True)
            self._meta = {
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "complete": False,
                "created": _now(),
                "closed": None,
                "versions": _versions(),
                "max_steps": max_steps,
                "tasks": [],
                "episodes": [],
                "num_episodes": 0,
                "num_steps": 0,
                "schema": None,
                **metadata,
            }
        (self.root / CHUNKS_DIR).mkdir(exist_ok=True)
        self._write_meta()

    # ----------------------------------------------------------------- internals
    def _write_meta(self) -> None:
        self._meta["num_episodes"] = len(self._meta["episodes"])
        self._meta["num_steps"] = sum(e["length"] for e in self._meta["episodes"])
        write_json_atomic(self.root / METADATA_FILE, self._meta)

    def _chunk_dir(self, episode: int) -> Path:
        return self.root / CHUNKS_DIR / f"{episode:08d}"

    def _cleanup_partial(self) -> None:
        """Remove whatever a killed writer left that metadata does not list (partial chunks, temp storage)."""
        listed = {e["episode"] for e in self._meta["episodes"] if e.get("chunk")}
        chunks = self.root / CHUNKS_DIR
        if chunks.is_dir():
            for child in chunks.iterdir():
                keep = child.name.isdigit() and int(child.name) in listed
                if not keep:
                    shutil.rmtree(child, ignore_errors=True)
        for child in list(self.root.iterdir()):
            if child.name.startswith(f".{METADATA_FILE}.tmp-"):  # a killed process's half-written metadata
                child.unlink(missing_ok=True)
            elif child.name.startswith(f".{STORAGE_DIR}.tmp"):
                shutil.rmtree(child, ignore_errors=True)
            elif child.name.startswith(f".{STORAGE_DIR}.old"):
                if (self.root / STORAGE_DIR).is_dir():
                    shutil.rmtree(child, ignore_errors=True)
                else:  # killed between the two renames of _consolidate: put the old storage back
                    os.replace(child, self.root / STORAGE_DIR)
        for e in self._meta["episodes"]:
            if e.get("chunk") and not self._chunk_dir(e["episode"]).is_dir():
                raise ValueError(f"{self.root}: metadata lists episode {e['episode']} but its chunk is missing")

    def _task_id(self, task: str, language: str | None) -> int:
        for entry in self._meta["tasks"]:
            if entry["name"] == task:
                if language is not None and entry["language"] != language:
                    raise ValueError(
                        f"task {task!r} already has language {entry['language']!r}, got {language!r}; "
                        "use another task name for another instruction"
                    )
                return entry["task_id"]
        task_id = len(self._meta["tasks"])
        self._meta["tasks"].append({"task_id": task_id, "name": task, "language": language if language else task})
        return task_id

    @property
    def num_episodes(self) -> int:
        """Number of complete episodes written so far (including resumed ones)."""
        return len(self._meta["episodes"])

    @property
    def metadata(self) -> dict:
        """A copy of the metadata as it is on disk."""
        return json.loads(json.dumps(self._meta))

    def _prepare(self, td: TensorDictBase, episode: int, task_id: int) -> TensorDictBase:
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"add_episode expects a TensorDict with batch_size [T], got {type(td).__name__}")
        if td.batch_dims != 1:
            raise ValueError(
                f"episode tensordict must have batch_size [T], got {list(td.batch_size)}; split a batched rollout "
                "[B, T] with td.unbind(0) and add each episode (trimmed at its first done) separately"
            )
        T = td.batch_size[0]
        if T == 0:
            raise ValueError("episode is empty (batch_size [0]); expected at least one step")
        if td.device is not None and td.device.type != "cpu":
            td = td.cpu()
        # drop non-tensor entries (language lives in the task table) and ("next", pixels)
        drop = []
        for key, value in td.items(include_nested=True, leaves_only=True, is_leaf=lambda cls: True):
            if isinstance(value, (NonTensorData, NonTensorStack)):
                drop.append(key)
        td = td.exclude(*drop) if drop else td
        nxt = td.get(keys.NEXT, default=None)
        if nxt is not None:
            pix = [(keys.NEXT,) + (k if isinstance(k, tuple) else (k,))
                   for k, v in nxt.items(include_nested=True, leaves_only=True)
                   if v.dtype == torch.uint8 and v.ndim >= 4]
            if pix:
                td = td.exclude(*pix)
        td = td.to_tensordict() if not type(td) is TensorDict else td.copy()
        action = td.get(keys.ACTION, default=None)
        if action is None:
            raise KeyError(f"episode has no {keys.ACTION!r} entry (found: {sorted(map(_key_str, td.keys(True, True)))})")
        if not action.is_floating_point():
            raise TypeError(f"episode {keys.ACTION!r} has dtype {action.dtype}; expected a floating dtype")
        bad = ~torch.isfinite(action)
        if bad.any():
            steps = bad.reshape(T, -1).any(-1).nonzero().squeeze(-1).tolist()
            raise ValueError(f"episode {keys.ACTION!r} has NaN or inf values at steps {steps[:10]}")
        if (keys.NEXT, keys.DONE) not in td.keys(True):
            done = torch.zeros(T, 1, dtype=torch.bool)
            done[-1] = True
            td.set((keys.NEXT, keys.DONE), done)
        if keys.DONE not in td.keys():
            td.set(keys.DONE, torch.zeros(T, 1, dtype=torch.bool))
        is_init = torch.zeros(T, 1, dtype=torch.bool)
        is_init[0] = True
        td.set(keys.EPISODE, torch.full((T,), episode, dtype=torch.int64))
        td.set(keys.IS_INIT, is_init)
        td.set(keys.STEP, torch.arange(T, dtype=torch.int64).unsqueeze(-1))
        td.set(keys.TASK_ID, torch.full((T, 1), task_id, dtype=torch.int64))
        return td.contiguous()

    def _check_schema(self, schema: dict) -> None:
        ref = self._meta["schema"]
        if ref is None:
            return
        missing = sorted(set(ref) - set(schema))
        extra = sorted(set(schema) - set(ref))
        if missing or extra:
            raise ValueError(
                f"{self.root}: episode {self.num_episodes} keys differ from the dataset's: missing {missing}, "
                f"unexpected {extra}; every episode must have the same entries"
            )
        for key, spec in schema.items():
            if spec != ref[key]:
                raise ValueError(
                    f"{self.root}: episode {self.num_episodes} entry {key!r} has shape {spec['shape']} dtype "
                    f"{spec['dtype']}; the dataset stores shape {ref[key]['shape']} dtype {ref[key]['dtype']}"
                )

    # ----------------------------------------------------------------- public
    def add_episode(self, td: TensorDictBase, task: str | None = None, language: str | None = None) -> int:
        """Write one episode and return its id.

        Args:
            td: episode TensorDict with batch_size ``[T]`` (see the module docstring for the layout).
            task: task name; episodes with the same name share a ``task_id``. Defaults to the language, or
                ``"default"``.
            language: the task's instruction. Defaults to ``td[keys.LANGUAGE]`` when present, else the task name.

        Returns:
            The episode id (0, 1, ... in write order, continuing after resumed episodes).
        """
        if self._closed:
            raise ValueError(f"{self.root}: writer is closed; open a new DemoWriter(root, resume=True) to append")
        language = language if language is not None else (_first_language(td) if isinstance(td, TensorDictBase) else None)
        task = task if task is not None else (language if language is not None else "default")
        episode = (self._meta["episodes"][-1]["episode"] + 1) if self._meta["episodes"] else 0
        n_tasks = len(self._meta["tasks"])
        task_id = self._task_id(task, language)
        try:
            td = self._prepare(td, episode, task_id)
            T = td.batch_size[0]
            max_steps = self._meta.get("max_steps")
            if max_steps is not None and self._meta["num_steps"] + T > max_steps:
                raise ValueError(
                    f"{self.root}: episode of {T} steps would exceed max_steps={max_steps} "
                    f"({self._meta['num_steps']} steps stored); pass a larger max_steps"
                )
            schema = _schema(td)
            self._check_schema(schema)
        except Exception:
            del self._meta["tasks"][n_tasks:]  # a rejected episode must not leave a new task behind
            raise
        final = self._chunk_dir(episode)
        tmp = final.with_name(f".tmp-{final.name}")
        shutil.rmtree(tmp, ignore_errors=True)
        # a memmap write into a full disk dies of SIGBUS with no message: refuse it up front instead
        check_free_space(self.root, td.bytes(), what=f"write episode {episode}")
        # copy_existing: an episode read from another dataset (DemoDataset.episode) is memmap-backed already
        try:
            td.memmap(tmp, copy_existing=True)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)  # nothing half-written stays behind
            raise
        success = None
        for key in ((keys.NEXT, keys.SUCCESS), keys.SUCCESS):
            if key in td.keys(True):
                success = bool(td.get(key).any())
                break
        if self._meta["schema"] is None:
            self._meta["schema"] = schema
        self._meta["episodes"].append(
            {"episode": episode, "task_id": task_id, "length": T, "success": success, "chunk": True}
        )
        self._write_meta()
        return episode

    def close(self, extra_metadata: Mapping[str, Any] | None = None) -> None:
        """Consolidate the episodes into ``<root>/storage`` and mark the dataset complete.

        Args:
            extra_metadata: JSON-serialisable entries added to the metadata (e.g. the expert's success rate).
        """
        if self._closed:
            return
        extra = dict(extra_metadata or {})
        clash = sorted(set(extra) & set(RESERVED_METADATA))
        if clash:
            raise ValueError(f"extra_metadata keys {clash} are reserved by the dataset format; rename them")
        episodes = self._meta["episodes"]
        if not episodes:
            raise ValueError(f"{self.root}: no episode was written; add at least one before close()")
        if any(e.get("chunk") for e in episodes):
            self._consolidate()
        # per-leaf checksums of the final storage, for verify() (open and sampling never hash)
        self._meta["checksums"] = {"algorithm": CHECKSUM_ALGORITHM,
                                   "leaves": storage_checksums(self.root / STORAGE_DIR, self._meta["schema"])}
        self._meta.update(extra)
        self._meta["complete"] = True
        self._meta["closed"] = _now()
        self._write_meta()
        shutil.rmtree(self.root / CHUNKS_DIR, ignore_errors=True)
        self._closed = True

    def _consolidate(self) -> None:
        episodes = self._meta["episodes"]
        N = sum(e["length"] for e in episodes)
        old = self.root / STORAGE_DIR
        schema = self._meta["schema"]
        # every source is checked as open() checks it before it is copied: a missing or short leaf file would
        # otherwise be copied as zeros into a dataset marked complete
        sources = []
        stored = [e for e in episodes if not e.get("chunk")]
        if old.is_dir():
            old_td = load_checked(old, schema, sum(e["length"] for e in stored), episodes=stored)
            offset = 0
            for e in stored:
                sources.append(old_td[offset: offset + e["length"]])
                offset += e["length"]
        for e in episodes:
            if e.get("chunk"):
                sources.append(load_checked(self._chunk_dir(e["episode"]), schema, e["length"],
                                            what=f"episode {e['episode']} of", episodes=[e]))
        tmp = self.root / f".{STORAGE_DIR}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        check_free_space(self.root, sum(leaf_nbytes(spec, N) for spec in schema.values()), what="consolidate")
        first = sources[0]
        from torchrl_skills.utils import progress

        try:
            out = TensorDict(batch_size=[N])
            out.memmap_(tmp)
            for key, value in first.items(include_nested=True, leaves_only=True):
                out.make_memmap(key, (N,) + tuple(value.shape[1:]), dtype=value.dtype)
            offset = 0
            for src in progress(sources, desc="consolidating demos", disable=True if len(sources) < 100 else None):
                T = src.batch_size[0]
                out[offset: offset + T] = src
                offset += T
            del out, sources
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        # swap: storage.tmp -> storage (the old one, if any, is removed only after the new one is complete)
        if old.is_dir():
            trash = self.root / f".{STORAGE_DIR}.old-{os.getpid()}"
            os.replace(old, trash)
            os.replace(tmp, old)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, old)
        for e in episodes:
            e.pop("chunk", None)
        self._write_meta()

    def __enter__(self) -> "DemoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            logger.warning(
                "%s left incomplete after %s (%d episodes kept); continue with DemoWriter(root, resume=True)",
                self.root, exc_type.__name__, self.num_episodes,
            )
