"""Batch-sampling throughput: our memmap demo dataset vs reading the same windows from HDF5 with h5py.

A batch is 32 windows x 50 steps of two 84x84 uint8 cameras, plus actions and proprio. The memmap side uses
``DemoDataset.window_buffer`` (TensorStorage over the memmap, SliceSampler, ``batch_time`` layout). The HDF5 side
reads the same (episode, start) windows with h5py slicing (``f["data/demo_i/obs/<cam>"][s:s + 50]``), the access
pattern of robomimic's ``SequenceDataset`` without in-memory caching, from an uncompressed file and (unless
``--no-gzip``) from a gzip-compressed copy (as robomimic's ``dataset_states_to_obs --compress`` writes). Both read from
a warm page cache (the files were just written); the figures are per batch, medians over ``--iters`` batches.

    python benchmarks/bench_sampling.py [--episodes 40] [--length 120] [--iters 30] [--no-gzip] [--no-hold]
        [--dir /tmp/x]

Fresh output tensors would dominate the memmap side's cost (page faults on ~70 MB per batch), so
``window_buffer`` gathers into reused output blocks by default (``reuse_buffers=True``); the
``reuse_buffers=False`` row is the old path that allocates fresh tensors every batch. The readers are timed
interleaved (one batch of each in turn, ``--iters`` rounds) and each timed call keeps the previous batch alive, as
``batch = rb.sample()`` in a training loop does. A second pass (unless ``--no-reuse-freed-memory``) calls
:func:`torchrl_skills.data.reuse_freed_memory` so that glibc keeps freed blocks (which helps h5py's fresh arrays and
the fresh-tensor path too), and times every reader again in the same process. ``THP_MEM_ALLOC_ENABLE=1`` (torch
allocates CPU tensors on transparent huge pages) has a similar effect.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset, DemoWriter, export_robomimic
from torchrl_skills.testing import make_episode

CAMS = {keys.IMAGE: "agentview_image", keys.WRIST_IMAGE: "robot0_eye_in_hand_image"}


def smooth_frames(T: int, seed: int) -> torch.Tensor:
    """Camera-like uint8 frames [T, 3, 84, 84]: a slowly drifting low-frequency scene plus mild noise.

    Random noise would be incompressible, which flatters gzip HDF5; these compress roughly like rendered frames.
    """
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 3, 6, 6, generator=g)
    drift = torch.rand(1, 3, 6, 6, generator=g) - 0.5
    t = torch.linspace(0, 1, T).view(T, 1, 1, 1)
    low = torch.nn.functional.interpolate(base + t * drift, size=(84, 84), mode="bicubic", align_corners=False)
    noise = torch.randint(-1, 2, (T, 3, 84, 84), generator=g)
    return (low.clamp(0, 1) * 255 + noise).clamp(0, 255).to(torch.uint8)


def build(root: Path, episodes: int, length: int) -> DemoDataset:
    if (root / "ds" / "metadata.json").is_file():  # --dir given and already built: reuse
        ds = DemoDataset.open(root / "ds")
        if ds.num_episodes == episodes and set(ds.episode_lengths) == {length}:
            return ds
        shutil.rmtree(root / "ds")
    with DemoWriter(root / "ds", metadata={"env": "bench"}) as w:
        for i in range(episodes):
            td = make_episode(length, image_keys=(), seed=i)
            for j, key in enumerate(CAMS):
                td.set(key, smooth_frames(length, seed=2 * i + j))
            w.add_episode(td, task="bench")
    return DemoDataset.open(root / "ds")


def gzip_copy(src: Path, dst: Path) -> None:
    with h5py.File(src) as fi, h5py.File(dst, "w") as fo:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                comp = "gzip" if obj.ndim == 4 else None  # level 4, h5py's automatic chunk shape
                fo.create_dataset(name, data=obj[()], compression=comp)
        fi.visititems(visit)
        for k, v in fi["data"].attrs.items():
            fo["data"].attrs[k] = v
        for demo in fi["data"]:
            for k, v in fi["data"][demo].attrs.items():
                fo["data"][demo].attrs[k] = v


def h5_batch(f, windows, L: int):
    """Read windows [(episode, start)] like robomimic's SequenceDataset (h5py slices, pad by repeating the last)."""
    out = {name: [] for name in (*CAMS.values(), "actions", "robot0_joint_pos", "robot0_gripper_qpos")}
    for ep, s in windows:
        g = f[f"data/demo_{ep}"]
        T = int(g.attrs["num_samples"])
        e = min(s + L, T)
        for name in out:
            arr = g[name if name == "actions" else f"obs/{name}"][s:e]
            if e - s < L:
                arr = np.concatenate([arr, np.repeat(arr[-1:], L - (e - s), 0)], 0)
            out[name].append(arr)
    batch = {k: torch.from_numpy(np.stack(v)) for k, v in out.items()}
    for name in CAMS.values():
        batch[name] = batch[name].permute(0, 1, 4, 2, 3).contiguous()  # HWC -> CHW, as the memmap stores
    return batch


def timeit_interleaved(fns: dict, iters: int, hold: bool = True, warmup: int = 3) -> dict[str, list[float]]:
    """Per-call wall times of each reader, one call of each in turn per round (so load drift hits all alike).

    With ``hold``, each reader's previous batch stays alive during its next call, as ``batch = rb.sample()`` in a
    loop does; without it every batch is dropped as soon as it is made.
    """
    held = {}
    for _ in range(warmup):
        for label, fn in fns.items():
            held[label] = fn()
    times = {label: [] for label in fns}
    for _ in range(iters):
        for label, fn in fns.items():
            if not hold:
                held.pop(label, None)
            t0 = time.perf_counter()
            held[label] = fn()
            times[label].append(time.perf_counter() - t0)
            if not hold:
                held.pop(label)
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--length", type=int, default=120)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--slice-len", type=int, default=50)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--no-gzip", dest="gzip", action="store_false", help="skip the gzip-compressed HDF5 copy")
    p.add_argument("--no-reuse-freed-memory", dest="reuse_freed_memory", action="store_false",
                   help="skip the second pass with torchrl_skills.data.reuse_freed_memory()")
    p.add_argument("--no-hold", dest="hold", action="store_false",
                   help="drop each batch at once instead of keeping the previous one alive during the next sample")
    p.add_argument("--dir", type=str, default=None, help="work directory (default: a temp dir, removed after)")
    args = p.parse_args()
    torch.manual_seed(0)
    work = Path(args.dir or tempfile.mkdtemp(prefix="bench_sampling_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        ds = build(work, args.episodes, args.length)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        h5 = work / "demos.hdf5"
        if not h5.exists():
            export_robomimic(ds, h5, image_keys=CAMS)
        t_export = time.perf_counter() - t0
        files = {"hdf5 (uncompressed)": h5}
        if args.gzip:
            gz = work / "demos_gzip.hdf5"
            if not gz.exists():
                gzip_copy(h5, gz)
            files["hdf5 (gzip)"] = gz
        B, L = args.batch, args.slice_len
        sizes = ", ".join(f"{p.stat().st_size / 2**20:.0f} MiB {label}" for label, p in files.items())
        print(f"dataset: {ds.num_episodes} episodes x {args.length} steps, 2 x 3x84x84 uint8 "
              f"({sum(f.stat().st_size for f in (work / 'ds' / 'storage').rglob('*.memmap')) / 2**20:.0f} MiB memmap, "
              f"{sizes}; hdf5 also holds next_obs images); written in {t_build:.1f} s, exported in {t_export:.1f} s")
        print(f"batch: {B} windows x {L} steps; median over {args.iters} interleaved rounds (warm page cache), "
              f"torch threads={torch.get_num_threads()}, THP_MEM_ALLOC_ENABLE={os.environ.get('THP_MEM_ALLOC_ENABLE', '0')}, "
              f"previous batch held: {args.hold}, load average {os.getloadavg()[0]:.2f}")
        rb = ds.window_buffer(batch_size=B, slice_len=L, seed=0)  # default: reuse_buffers=True
        rb_fresh = ds.window_buffer(batch_size=B, slice_len=L, seed=0, reuse_buffers=False)
        a, b = rb.sample(), rb_fresh.sample()
        assert a[keys.IMAGE].shape == (B, L, 3, 84, 84)
        assert all(torch.equal(a.get(k), b.get(k)) for k in a.keys(True, True) if isinstance(a.get(k), torch.Tensor))
        del a, b
        lengths = dict(zip(ds.episode_ids, ds.episode_lengths))
        gen = np.random.default_rng(0)

        def windows():
            eps = gen.choice(ds.episode_ids, size=B)
            return [(int(e), int(gen.integers(0, max(lengths[int(e)] - L, 0) + 1))) for e in eps]

        handles = {label: h5py.File(path, "r") for label, path in files.items()}

        def run_all(phase: str) -> dict:
            fns = {f"memmap window_buffer (default){phase}": rb.sample,
                   f"memmap window_buffer (reuse_buffers=False){phase}": rb_fresh.sample}
            for label, f in handles.items():
                assert h5_batch(f, windows(), L)["agentview_image"].shape == (B, L, 3, 84, 84)
                fns[f"h5py slices, {label}{phase}"] = lambda f=f: h5_batch(f, windows(), L)
            return timeit_interleaved(fns, args.iters, hold=args.hold)

        def show(results: dict) -> None:
            base = statistics.median(next(iter(results.values())))
            print(f"{'reader':66s} {'ms/batch':>9s} {'batches/s':>10s} {'vs default':>11s}")
            for label, times in results.items():
                med = statistics.median(times)
                print(f"{label:66s} {med * 1e3:9.1f} {1 / med:10.1f} {med / base:10.2f}x")

        show(run_all(""))
        if args.reuse_freed_memory:
            from torchrl_skills.data import reuse_freed_memory

            print(f"reuse_freed_memory() -> {reuse_freed_memory()}  (glibc keeps freed blocks for the next batch)")
            show(run_all(", reuse_freed_memory"))
        print(f"load average after: {os.getloadavg()[0]:.2f}")
        for f in handles.values():
            f.close()
    finally:
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
