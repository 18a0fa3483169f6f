"""Benchmark RobosuiteEnv against raw robosuite: step rate, reset time, frame cost (prints figures; not a test).

Measures, with rounds interleaved (raw, ours, raw, ours, ...) so that background load hits both alike:

1. env steps/s, raw ``robosuite.make(...).step`` vs ``RobosuiteEnv.rollout`` (the full TorchRL path: spec
   checks, TensorDict building, ``step_mdp``), state-only and with 2 x 84^2 cameras, both at the fast quality;
2. reset time, ``hard_reset=True`` vs ``False``;
3. step time with 2 x 84^2 cameras, render_quality ``"default"`` vs ``"fast"`` (and the mean frame difference).

Usage::

    python benchmarks/bench_robosuite_env.py --steps 200 --rounds 3
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from torchrl_skills.envs import _gl  # noqa: E402
from torchrl_skills.envs.robosuite import RobosuiteEnv  # noqa: E402

CAMERAS = ("agentview", "robot0_eye_in_hand")


def raw_env(task, cameras, size, fast, hard_reset=False):
    import mujoco
    import robosuite

    env = robosuite.make(
        task, robots="Panda", has_renderer=False, has_offscreen_renderer=bool(cameras), use_camera_obs=bool(cameras),
        camera_names=list(cameras) or "agentview", camera_heights=size, camera_widths=size, ignore_done=True,
        hard_reset=hard_reset,
    )
    if fast and cameras:  # the same settings RobosuiteEnv applies, without its context guard
        ctx = env.sim._render_context_offscreen
        ctx.gl_ctx.make_current()
        env.sim.model.vis.quality.offsamples = 0
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    env.reset()
    return env


def time_raw(env, steps, rng):
    actions = rng.uniform(-1, 1, size=(steps, 7))
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def time_ours(env, steps):
    env.reset()
    t0 = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - t0)


def step_rates(task, cameras, size, steps, rounds):
    rng = np.random.default_rng(0)
    raw = raw_env(task, cameras, size, fast=True)
    ours = RobosuiteEnv(task, cameras=cameras, image_size=size, horizon=10 * steps, seed=0)
    r_raw, r_ours = [], []
    for _ in range(rounds):
        r_raw.append(time_raw(raw, steps, rng))
        r_ours.append(time_ours(ours, steps))
    raw.close()
    ours.close()
    med_raw, med_ours = statistics.median(r_raw), statistics.median(r_ours)
    return {"raw_steps_per_s": med_raw, "ours_steps_per_s": med_ours, "overhead_pct": 100 * (med_raw / med_ours - 1)}


def reset_times(task, resets):
    out = {}
    for hard in (True, False):
        env = RobosuiteEnv(task, cameras=CAMERAS, image_size=84, hard_reset=hard, seed=0)
        env.reset()
        t0 = time.perf_counter()
        for _ in range(resets):
            env.reset()
        out["hard" if hard else "soft"] = (time.perf_counter() - t0) / resets
        env.close()
    return out


def quality(task, steps, rounds):
    envs = {q: RobosuiteEnv(task, cameras=CAMERAS, image_size=84, render_quality=q, horizon=10 * steps, seed=0)
            for q in ("default", "fast")}
    times = {q: [] for q in envs}
    for _ in range(rounds):
        for q, env in envs.items():
            times[q].append(1 / time_ours(env, steps))
    for env in envs.values():
        env.set_seed(0)
    frames = {q: env.reset()[("observation", "image")].float() for q, env in envs.items()}
    diff = (frames["default"] - frames["fast"]).abs().mean().item()
    for env in envs.values():
        env.close()
    ms = {q: 1000 * statistics.median(v) for q, v in times.items()}
    return {"step_ms_default": ms["default"], "step_ms_fast": ms["fast"], "speedup": ms["default"] / ms["fast"],
            "mean_abs_frame_diff_255": diff}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--steps", type=int, default=200, help="steps per timed round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median reported)")
    parser.add_argument("--resets", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    results = {
        "state_only": step_rates(args.task, (), 84, args.steps, args.rounds),
        "cameras_2x84_fast": step_rates(args.task, CAMERAS, 84, max(args.steps // 4, 10), args.rounds),
        "reset_s": reset_times(args.task, args.resets),
        "render_quality_2x84": quality(args.task, max(args.steps // 4, 10), args.rounds),
        "live_render_contexts_at_end": _gl.live_render_contexts(),
    }
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.json)
    return results


if __name__ == "__main__":
    main()
