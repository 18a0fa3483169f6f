"""Opt-in allocator tuning for sampling large pixel batches on CPU."""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["reuse_freed_memory"]

logger = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def reuse_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Let glibc keep and reuse freed large blocks instead of returning them to the OS (process-wide).

    A ``[32, 50]`` window batch of two 84×84 cameras is about 70 MB of fresh output tensors. By default glibc serves
    blocks above 32 MB with ``mmap`` and unmaps them on free, so every batch page-faults its whole output again;
    that is most of the sampling time. Raising ``M_MMAP_THRESHOLD`` / ``M_TRIM_THRESHOLD`` to ``threshold_bytes``
    serves them from the heap and keeps freed memory for the next batch (2–3× faster gathers measured here; see
    ``docs/data.md``). The cost: up to ``threshold_bytes`` of freed memory stays reserved by the process. The same
    effect without code: ``MALLOC_MMAP_THRESHOLD_=<bytes> MALLOC_TRIM_THRESHOLD_=<bytes>`` in the environment;
    ``THP_MEM_ALLOC_ENABLE=1`` (torch, huge pages) helps in a similar way.

    :meth:`~torchrl_skills.data.DemoDataset.window_buffer` no longer needs this: it gathers into reused output
    blocks by default (``reuse_buffers=True``). It still helps other code that allocates large fresh arrays.

    Args:
        threshold_bytes: the new thresholds (default 1 GiB).

    Returns:
        True if both settings were applied (glibc), False otherwise (other libc: nothing changes).

    Examples:
        >>> reuse_freed_memory()  # doctest: +SKIP
        True
    """
    if threshold_bytes <= 0:
        raise ValueError(f"threshold_bytes must be positive, got {threshold_bytes}")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        logger.info("reuse_freed_memory: no glibc mallopt here; allocator left unchanged")
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes))) and bool(mallopt(_M_TRIM_THRESHOLD, int(threshold_bytes)))
    if not ok:
        logger.info("reuse_freed_memory: mallopt refused threshold %d", threshold_bytes)
    return ok
