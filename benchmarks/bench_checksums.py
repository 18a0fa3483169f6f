"""Benchmark the dataset checksums on a ~1 GB demo dataset: hash throughput, verify(), close() and open() costs.

Run: ``python benchmarks/bench_checksums.py [--gb 1.0] [--dir /tmp/bench_ckdata]``

Writes a synthetic dataset of 84x84 RGB episodes (``--dir`` is reused when it already holds one of that size),
then prints, with the load average:

* the throughput of xxh3-64 (the stored checksum), crc32 and sha256 over the same leaf files, measured
  interleaved in 3 rounds (only ratios measured side by side mean anything on a shared machine);
* ``verify()`` (structure + every checksum) and ``DemoDataset.open`` (structure only: it never hashes);
* the share of ``close()`` that the checksums take (the hash time over the storage, against the whole close);
* window sampling from the opened dataset (it reads the memmaps directly: no hashing on this path).
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import statistics
import time
import zlib
from pathlib import Path

import torch


def _load() -> str:
    return "load avg %.2f %.2f %.2f" % os.getloadavg()


def _hash_files(files, algo: str) -> float:
    import xxhash

    t = time.perf_counter()
    for f in files:
        with open(f, "rb") as fh:
            if algo == "xxh3":
                h = xxhash.xxh3_64()
            elif algo == "sha256":
                h = hashlib.sha256()
            else:
                h = None
                crc = 0
            while True:
                block = fh.read(64 << 20)
                if not block:
                    break
                if h is None:
                    crc = zlib.crc32(block, crc)
                else:
                    h.update(block)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gb", type=float, default=1.0)
    ap.add_argument("--dir", default="/tmp/bench_ckdata")
    args = ap.parse_args()
    from torchrl_skills.data import DemoDataset, DemoWriter
    from torchrl_skills.data.integrity import leaf_path, verify
    from torchrl_skills.testing import make_episode

    root = Path(args.dir)
    T, size = 200, 84
    per_episode = T * 3 * size * size  # the image leaf dominates
    n = max(1, int(args.gb * 1e9 / per_episode))
    close_s = None
    try:
        ds = DemoDataset.open(root)
        if ds.num_episodes != n:
            raise ValueError
    except (FileNotFoundError, ValueError):
        shutil.rmtree(root, ignore_errors=True)
        print(f"writing {n} episodes of {T} steps ({n * per_episode / 1e9:.2f} GB of images) to {root} ...")
        w = DemoWriter(root)
        ep = make_episode(T, image_size=size, seed=0)
        for _ in range(n):
            w.add_episode(ep, task="t")
        t = time.perf_counter()
        w.close()
        close_s = time.perf_counter() - t
        ds = DemoDataset.open(root)
    schema = ds.metadata["schema"]
    files = [leaf_path(root / "storage", k) for k in schema]
    total = sum(f.stat().st_size for f in files)
    print(f"dataset: {ds.num_episodes} episodes, {ds.num_steps} steps, {total / 1e9:.3f} GB in {len(files)} leaves; {_load()}")
    _hash_files(files, "xxh3")  # warm the page cache
    rates = {a: [] for a in ("xxh3", "crc32", "sha256")}
    for _ in range(3):
        for a in rates:
            rates[a].append(total / 1e9 / _hash_files(files, a))
    for a, r in rates.items():
        print(f"{a:7s}: {statistics.median(r):.2f} GB/s (median of 3; {', '.join(f'{x:.2f}' for x in r)})")
    print(f"xxh3 / sha256 throughput: {statistics.median(rates['xxh3']) / statistics.median(rates['sha256']):.1f}x; "
          f"xxh3 / crc32: {statistics.median(rates['xxh3']) / statistics.median(rates['crc32']):.1f}x")
    t = time.perf_counter()
    rep = verify(root)
    verify_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(5):
        DemoDataset.open(root)
    open_s = (time.perf_counter() - t) / 5
    print(f"verify(): {verify_s:.2f} s ({rep['checksums']}); DemoDataset.open: {open_s * 1e3:.1f} ms (no hashing)")
    if close_s is not None:
        hash_s = total / 1e9 / statistics.median(rates["xxh3"])
        print(f"close(): {close_s:.2f} s, of which the checksums ~{hash_s:.2f} s ({100 * hash_s / close_s:.0f} %)")
    buf = ds.window_buffer(batch_size=64, slice_len=10)
    buf.sample()
    t = time.perf_counter()
    for _ in range(50):
        buf.sample()
    print(f"sampling: {(time.perf_counter() - t) / 50 * 1e3:.1f} ms per batch of 64 x 10 steps; {_load()}")
    torch.set_num_threads(torch.get_num_threads())


if __name__ == "__main__":
    main()
