"""Benchmark RobosuiteEnv against raw robosuite: step rate, reset time, frame cost (prints figures; not a test).

Measures in bracketed rounds (raw, ours 1, raw, ours 2, ..., raw: ``benchmarks/_rounds.py``) in one process so
that background load and the machine's drifting speed hit both sides alike, and reports medians over the rounds
with their 25-75th percentiles:

1. env steps/s, raw ``robosuite.make(...).step`` vs ``RobosuiteEnv`` driven four ways: ``rollout`` (no early
   stop, the default ``break_when_any_done=True``), a hand loop of ``env.step`` + ``step_mdp`` and one of
   ``env.step_and_maybe_reset``; state-only and with 2 x 84^2 cameras (fast quality). Both sides replay the same
   float32 actions from the same seeded start (the final states are compared: same physics, same contacts), and
   no reset is timed. The overhead is the median over rounds of ``our time per step / the mean of the raw ones just
   before and after it - 1``, with the 95 % confidence interval of that median and the rounds' 25-75th percentiles;
2. reset time, ``hard_reset=True`` vs ``False``;
3. step time with 2 x 84^2 cameras, render_quality ``"default"`` vs ``"fast"`` (and the mean frame difference).

The load average (``os.getloadavg``) is printed with the figures: on a shared machine only ratios measured
side by side mean something. The state-only rounds are timed with this thread's CPU time by default
(``--clock cpu``: single-threaded, time spent preempted by other jobs left out; ``--clock wall``:
``time.perf_counter``); the camera figures always use wall-clock time (rendering may run in other threads).
Many short rounds (``--steps 100 --rounds 20``) are steadier than a few long ones.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_robosuite_env.py --steps 200 --rounds 5
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from _rounds import bracketed_rounds, median_ci, spread  # noqa: E402  (benchmarks/_rounds.py, beside this script)
from torchrl_skills.envs import _gl  # noqa: E402
from torchrl_skills.envs.robosuite import RobosuiteEnv  # noqa: E402

CAMERAS = ("agentview", "robot0_eye_in_hand")
#: how RobosuiteEnv is driven: name -> loop(env, td, actions) running len(actions) steps from a reset td
LOOPS = ("evaluation loop", "rollout", "rollout_break", "step+step_mdp", "step_and_maybe_reset")
SEED = 0


def raw_env(task, cameras, size, fast, hard_reset=False, seed=SEED):
    import mujoco
    import robosuite

    env = robosuite.make(
        task, robots="Panda", has_renderer=False, has_offscreen_renderer=bool(cameras), use_camera_obs=bool(cameras),
        camera_names=list(cameras) or "agentview", camera_heights=size, camera_widths=size, ignore_done=True,
        hard_reset=hard_reset, seed=seed,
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


def _raw_reset(env):
    # what RobosuiteWrapper.set_seed(SEED) + reset do: the shared rng reseeded in place
    env.rng.bit_generator.state = np.random.default_rng(SEED).bit_generator.state
    return env.reset()


def time_raw(env, actions, clock=time.perf_counter, touch: torch.Tensor | None = None) -> tuple[float, np.ndarray]:
    """Steps/s of robosuite's own step; with ``touch``, each step also indexes that torch tensor (one ~1 us torch op,
    result unused): the control that shows what any torch code between two physics steps costs the physics."""
    _raw_reset(env)
    t0 = clock()
    if touch is None:
        for a in actions:
            obs, *_ = env.step(a)
    else:
        for i, a in enumerate(actions):
            touch[i]
            obs, *_ = env.step(a)
    return len(actions) / (clock() - t0), np.asarray(obs["robot0_eef_pos"])


def _policy(actions: torch.Tensor):
    it = iter(actions)

    def policy(td):
        return td.set("action", next(it))

    return policy


def time_ours(env, actions, loop: str = "rollout", clock=time.perf_counter) -> tuple[float, np.ndarray]:
    """Steps/s of one loop over ``actions`` (a tensor or a list of action tensors) from a seeded reset (the reset is
    not timed)."""
    env.set_seed(SEED)
    td = env.reset()
    n = len(actions)
    t0 = clock()
    if loop in ("rollout", "rollout_break"):
        env.rollout(n, _policy(actions), auto_reset=False, tensordict=td, break_when_any_done=loop == "rollout_break")
    elif loop == "step+step_mdp":
        for a in actions:
            td.set("action", a)
            td = step_mdp(env.step(td))
    elif loop == "step_and_maybe_reset":
        for a in actions:
            td.set("action", a)
            _, td = env.step_and_maybe_reset(td)
    elif loop == "evaluation loop":  # what rollout_episodes runs (torchrl_skills.evaluation.rollout._step_loop)
        from torchrl_skills.evaluation.rollout import _step_loop

        _step_loop(env, _policy(actions), n, td=td, keep=[("next", "done"), ("next", "reward"), ("next", "success")])
    else:
        raise ValueError(f"unknown loop {loop!r}; loops: {LOOPS}")
    return n / (clock() - t0), np.asarray(env.raw_obs["robot0_eef_pos"])


def step_rates(task, cameras, size, steps, rounds, loops=LOOPS, clock=time.perf_counter, control=False):
    actions_t = torch.from_numpy(np.random.default_rng(SEED).uniform(-1, 1, size=(steps, 7)).astype(np.float32))
    # the per-step action objects, built before any timed loop: float64 rows (the values our env hands robosuite)
    # for the raw env, float32 tensors for ours
    actions = list(actions_t.numpy().astype(np.float64))
    touch, actions_t = actions_t, list(actions_t.unbind(0))
    raw = raw_env(task, cameras, size, fast=True)
    ours = RobosuiteEnv(task, cameras=cameras, image_size=size, horizon=10 * steps, seed=SEED)
    ends = {}

    def raw_side():
        rate, ends["raw"] = time_raw(raw, actions, clock)
        return rate

    def our_side(loop):
        def side():
            rate, end = time_ours(ours, actions_t, loop, clock)
            ends["same"] = ends.get("same", True) and bool(np.allclose(end, ends["raw"], atol=1e-9))
            return rate
        return side

    sides = {"raw + torch op": lambda: time_raw(raw, actions, clock, touch=touch)[0]} if control else {}
    sides.update({loop: our_side(loop) for loop in loops})
    rates = bracketed_rounds(raw_side, sides, rounds)
    raw.close()
    ours.close()
    out = {"steps_per_round": steps, "rounds": rounds, "same_final_state_as_raw": ends["same"],
           "clock": "cpu" if clock is time.thread_time else "wall"}
    out["raw_steps_per_s"] = statistics.median(rates["raw"])
    for name in sides:
        # per-round ratio against the raw runs just before and after (benchmarks/_rounds.py), median over rounds
        med, q1, q3 = spread(rates[name]["overheads_pct"])
        out[name] = {"steps_per_s": statistics.median(rates[name]["rates"]), "overhead_pct": med,
                     "overhead_pct_median_ci95": list(median_ci(rates[name]["overheads_pct"])),
                     "overhead_pct_25_75": [q1, q3]}
    out["loadavg_1_5_15"] = os.getloadavg()
    return out


def stubbed_cost_us(task, steps, rounds, loops=LOOPS):
    """Time per step of each loop with robosuite's step replaced by a stub returning a fixed observation.

    What is left is the wrapper's and torchrl's own time per step (in us), with warm caches: a floor, and far
    less noisy on a loaded machine than the difference of two step rates. ``stub`` is the stub call alone.
    """
    env = RobosuiteEnv(task, cameras=(), horizon=10 * steps, seed=SEED)
    env.reset()
    obs = env.base_env._get_observations()
    env.base_env.step = lambda action: (obs, 0.0, False, {})  # shadows the method on this instance only
    actions = torch.zeros(steps, 7)
    times = {name: [] for name in ("stub", *loops)}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for a in actions.numpy():
            env.base_env.step(a)
        times["stub"].append((time.perf_counter() - t0) / steps)
        for loop in loops:
            times[loop].append(1 / time_ours(env, actions, loop)[0])
    env.close()
    return {name: 1e6 * statistics.median(v) for name, v in times.items()}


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
    actions = torch.from_numpy(np.random.default_rng(SEED).uniform(-1, 1, size=(steps, 7)).astype(np.float32))
    for _ in range(rounds):
        for q, env in envs.items():
            times[q].append(1 / time_ours(env, actions)[0])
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
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (median reported; >= 5)")
    parser.add_argument("--resets", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    parser.add_argument("--state-only", action="store_true", help="only the state-only step rates")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="state-only round timer: this thread's CPU time (default) or wall-clock time")
    args = parser.parse_args(argv)
    if args.rounds < 5:
        parser.error(f"--rounds must be >= 5 (a median of fewer interleaved rounds is noise), got {args.rounds}")
    torch.set_num_threads(1)
    results = {
        "state_only": step_rates(args.task, (), 84, args.steps, args.rounds,
                                 clock=time.thread_time if args.clock == "cpu" else time.perf_counter, control=True),
        "state_only_physics_stubbed_us_per_step": stubbed_cost_us(args.task, 1000, args.rounds),
    }
    if not args.state_only:
        results["cameras_2x84_fast"] = step_rates(
            args.task, CAMERAS, 84, max(args.steps // 4, 10), args.rounds, loops=("rollout", "step+step_mdp")
        )
        results["reset_s"] = reset_times(args.task, args.resets)
        results["render_quality_2x84"] = quality(args.task, max(args.steps // 4, 10), args.rounds)
        results["live_render_contexts_at_end"] = _gl.live_render_contexts()
    results["loadavg_1_5_15_at_end"] = os.getloadavg()
    text = json.dumps(results, indent=2)
    print(text)
    so = results["state_only"]
    print(f"[state only] {so['rounds']} rounds x {so['steps_per_round']} steps ({so['clock']} clock), same final state "
          f"as raw: {so['same_final_state_as_raw']}; raw robosuite {1e3 / so['raw_steps_per_s']:.3f} ms/step; "
          "load avg %.2f %.2f %.2f" % tuple(so["loadavg_1_5_15"]))
    for name, fig in so.items():
        if isinstance(fig, dict):
            (lo, hi), (q1, q3) = fig["overhead_pct_median_ci95"], fig["overhead_pct_25_75"]
            print(f"[state only] {name:22s}: {fig['steps_per_s']:8.1f} steps/s  overhead {fig['overhead_pct']:5.1f}% "
                  f"(95% CI of the median {lo:5.1f} to {hi:5.1f}; rounds' 25-75th percentiles {q1:5.1f} to {q3:5.1f})")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.json)
    return results


if __name__ == "__main__":
    main()
