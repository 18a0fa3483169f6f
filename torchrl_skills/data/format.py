"""The on-disk format of a demo dataset: file names, the metadata file and how it is written and read.

A leaf of :mod:`torchrl_skills.data` (it imports nothing of the package): the writer, the dataset and the integrity
checks all read it.
"""
from __future__ import annotations

import datetime
import json
import os
from pathlib import Path
from typing import Any

import torch

__all__ = ["METADATA_FILE", "STORAGE_DIR", "CHUNKS_DIR", "FORMAT_NAME", "FORMAT_VERSION", "RESERVED_METADATA",
           "write_json_atomic", "read_metadata", "key_str"]

METADATA_FILE = "metadata.json"
STORAGE_DIR = "storage"
CHUNKS_DIR = "chunks"
FORMAT_NAME = "torchrl_skills.demos"
FORMAT_VERSION = 1

#: Entries of the metadata that the writer owns; caller metadata may not use these names.
RESERVED_METADATA = (
    "format", "format_version", "complete", "created", "closed", "versions", "tasks", "episodes",
    "num_episodes", "num_steps", "schema", "max_steps", "checksums",
)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _versions() -> dict:
    import numpy
    import tensordict
    import torchrl

    out = {"torch": torch.__version__, "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
           "numpy": numpy.__version__}
    try:
        from importlib.metadata import version

        out["torchrl_skills"] = version("torchrl-skills")
    except Exception:  # noqa: BLE001 - not installed as a distribution (e.g. running from a checkout)
        out["torchrl_skills"] = "unknown"
    return out


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` via a temporary file and ``os.replace`` (never half-written)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:  # name the user's file, not the hidden temporary one
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from None


def read_metadata(root: str | os.PathLike) -> dict:
    """Read ``<root>/metadata.json`` of a demo dataset.

    Raises:
        FileNotFoundError: if ``root`` holds no dataset.
        ValueError: if the file is not a torchrl_skills demo dataset's metadata.
    """
    path = Path(root) / METADATA_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{root}: no demo dataset here ({METADATA_FILE} not found); write one with DemoWriter")
    with open(path) as f:
        try:
            meta = json.load(f)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {meta['format_version']} is newer than this library's {FORMAT_VERSION}; "
            "upgrade torchrl_skills"
        )
    return meta


def key_str(key) -> str:
    """A (nested) TensorDict key as the dotted name the schema and the leaf files use."""
    return ".".join(key) if isinstance(key, tuple) else str(key)



_key_str = key_str
