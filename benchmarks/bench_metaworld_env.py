"""Benchmark MetaWorldEnv: step rate raw vs wrapped, reset time, frame time by render quality.

Run: ``MUJOCO_GL=egl python benchmarks/bench_metaworld_env.py [--task pick-place-v3] [--steps 2000]``

Prints one line per figure. Raw and wrapped step rates are measured interleaved, in rounds, in one process
(the machine is shared, so only ratios measured side by side are meaningful).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def _raw_steps(raw, n: int, actions: np.ndarray) -> float:
    raw.reset()
    t = time.perf_counter()
    for i in range(n):
        if raw.curr_path_length >= raw.max_path_length:
            raw.reset()
        raw.step(actions[i])
    return n / (time.perf_counter() - t)


def _env_steps(env, n: int, actions: torch.Tensor) -> float:
    td = env.reset()
    t = time.perf_counter()
    for i in range(n):
        td["action"] = actions[i]
        td = env.step_and_maybe_reset(td)[1]
    return n / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="pick-place-v3")
    parser.add_argument("--steps", type=int, default=2000, help="steps per round for the step-rate figures")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=100, help="frames per render-quality figure")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from torchrl_skills.envs.metaworld import MetaWorldEnv, _make_variations

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(args.steps, 4)).astype(np.float32)
    actions_t = torch.from_numpy(actions)

    # ---------------------------------------------------------------- step rate, state only
    raw = ALL_V3_ENVIRONMENTS[args.task]()
    raw.set_task(_make_variations(args.task, False, 0)[0])
    env = MetaWorldEnv(args.task, cameras=(), seed=0)
    raw_rates, env_rates = [], []
    for _ in range(args.rounds):
        raw_rates.append(_raw_steps(raw, args.steps, actions))
        env_rates.append(_env_steps(env, args.steps, actions_t))
    r, e = statistics.median(raw_rates), statistics.median(env_rates)
    print(f"[state only] raw metaworld step(): {r:8.1f} steps/s  ({1e3 / r:.3f} ms/step)")
    print(f"[state only] MetaWorldEnv.step_and_maybe_reset: {e:8.1f} steps/s  ({1e3 / e:.3f} ms/step)")
    print(f"[state only] wrapper overhead: {100 * (r / e - 1):.1f}% time per step (median of {args.rounds} rounds)")

    # ---------------------------------------------------------------- reset time
    n_reset = 20
    t = time.perf_counter()
    for _ in range(n_reset):
        env.reset()
    print(f"[reset] MetaWorldEnv.reset (new variation, state only): {1e3 * (time.perf_counter() - t) / n_reset:.1f} ms")
    t = time.perf_counter()
    for _ in range(n_reset):
        raw.reset()
    print(f"[reset] raw metaworld reset: {1e3 * (time.perf_counter() - t) / n_reset:.1f} ms")
    env.close()

    # ---------------------------------------------------------------- frames
    for quality in ("default", "fast"):
        for size in (64, 128):
            env = MetaWorldEnv(args.task, cameras=("corner",), image_size=size, render_quality=quality, seed=0)
            env.reset()
            env.render_camera("corner")
            t = time.perf_counter()
            for _ in range(args.frames):
                env.render_camera("corner")
            ms = 1e3 * (time.perf_counter() - t) / args.frames
            print(f"[render] corner {size}x{size} quality={quality}: {ms:.1f} ms/frame")
            env.close()
    fast = MetaWorldEnv(args.task, cameras=("corner",), render_quality="fast", seed=0)
    slow = MetaWorldEnv(args.task, cameras=("corner",), render_quality="default", seed=0)
    a, b = fast.reset()["observation", "image"], slow.reset()["observation", "image"]
    print(f"[render] fast vs default 64x64 frame: mean |diff| {(a.float() - b.float()).abs().mean():.2f}/255")
    for e in (fast, slow):
        e.close()

    # ---------------------------------------------------------------- full step with one 64x64 camera
    env = MetaWorldEnv(args.task, cameras=("corner",), seed=0)
    n = 300
    rate = _env_steps(env, n, actions_t[:n])
    print(f"[pixels] MetaWorldEnv step with corner 64x64 (fast): {rate:.1f} steps/s ({1e3 / rate:.1f} ms/step)")
    env.close()


if __name__ == "__main__":
    main()
