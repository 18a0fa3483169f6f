"""Benchmark MetaWorldEnv: step rate raw vs wrapped, reset time, frame time by render quality.

Run: ``OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_metaworld_env.py [--task pick-place-v3] [--steps 2000]``

Prints one line per figure, with the load average. Raw and wrapped step rates are measured in >= 5 bracketed
rounds in one process (the machine is shared, so only ratios measured side by side are meaningful): each way of
stepping runs between two raw MetaWorld runs (``benchmarks/_rounds.py``), all replay the same actions (built before
the timed loops: numpy rows for MetaWorld, tensors for ours) from the same task variation and start state, no reset
is timed, and the overhead is the median over rounds of ``our time per step / mean of the two raw ones - 1``, with
the 95 % confidence interval of that median and the rounds' 25-75th percentiles. Rounds are timed with this
thread's CPU time by default (``--clock cpu``: the process is single-threaded, and time spent preempted by other jobs
is left out); ``--clock wall`` uses ``time.perf_counter``. Many short rounds (``--steps 250 --rounds 20``) are steadier than a few long ones.
The wrapper is driven six ways: our ``_step`` alone, the evaluation loop (``rollout_episodes``), ``rollout``
(no early stop / the default ``break_when_any_done=True``), a hand loop of ``env.step`` + ``step_mdp`` and
one of ``env.step_and_maybe_reset``. Also printed: a control (raw MetaWorld with one torch op before each step),
where the extra time goes (inside MetaWorld's step, i.e. slowed physics, vs outside it), the wrapper's and
TorchRL's own time per step with the physics stubbed, and with ``--floors`` our ``_step`` built up piece by piece.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from functools import partial

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from _rounds import bracketed_rounds, median_ci, spread  # noqa: E402  (benchmarks/_rounds.py, beside this script)

LOOPS = ("inner _step", "evaluation loop", "rollout", "rollout_break", "step+step_mdp", "step_and_maybe_reset")


def _load() -> str:
    return "load avg %.2f %.2f %.2f" % os.getloadavg()


#: the round timer (set in main from --clock): this thread's CPU time, or wall-clock time
_clock = time.thread_time


def _raw_steps(raw, actions: list, touch: torch.Tensor | None = None, clock=None) -> tuple[float, np.ndarray]:
    """Steps/s of MetaWorld's own step; with ``touch``, each step also indexes that torch tensor (one small torch op,
    its result unused): the control that shows what any torch code between two physics steps costs the physics."""
    clock = clock or _clock
    raw.reset()
    t = clock()
    if touch is None:
        for a in actions:
            obs, *_ = raw.step(a)
    else:
        for i, a in enumerate(actions):
            touch[i]
            obs, *_ = raw.step(a)
    return len(actions) / (clock() - t), obs


def _policy(actions: torch.Tensor):
    it = iter(actions)
    return lambda td: td.set("action", next(it))


def _env_steps(env, actions: list, loop: str, clock=None) -> tuple[float, np.ndarray]:
    """Steps/s of one way of driving the wrapper over ``actions`` (action tensors) from a reset (the reset is not
    timed), timed with ``clock`` (default: the ``--clock`` timer)."""
    clock = clock or _clock
    td = env.reset()
    t = clock()
    if loop in ("rollout", "rollout_break"):
        env.rollout(len(actions), _policy(actions), auto_reset=False, tensordict=td, break_when_any_done=loop == "rollout_break")
    elif loop == "step+step_mdp":
        for a in actions:
            td.set("action", a)
            td = step_mdp(env.step(td))
    elif loop == "step_and_maybe_reset":
        for a in actions:
            td.set("action", a)
            td = env.step_and_maybe_reset(td)[1]
    elif loop == "evaluation loop":  # what rollout_episodes runs (torchrl_skills.evaluation.rollout._step_loop)
        from torchrl_skills.evaluation.rollout import _step_loop

        it = iter(actions)
        _step_loop(env, lambda td: td.set("action", next(it)), len(actions), td=td,
                   keep=[("next", "done"), ("next", "reward"), ("next", "success")])
    elif loop == "inner _step":  # our _step alone (MetaWorld step + building the output), no torchrl machinery
        for a in actions:
            td.set("action", a)
            env._step(td)
    else:
        raise ValueError(f"unknown loop {loop!r}; loops: {LOOPS}")
    return len(actions) / (clock() - t), env.raw_obs


def _timed_step(sim, acc: list):
    """Shadow ``sim.step`` (on this instance) with a wrapper adding its time (``--clock``) to ``acc[0]``; returns an
    undo."""
    step, pc = sim.step, _clock

    def timed(action):
        t = pc()
        out = step(action)
        acc[0] += pc() - t
        return out

    sim.step = timed
    return lambda: sim.__dict__.pop("step", None)


def _where_time_goes(raw, env, raw_actions: list, env_actions: list, rounds: int) -> dict:
    """Per step, time (``--clock``) inside MetaWorld's ``step`` and outside it (us), for raw MetaWorld, our ``_step``
    alone and the evaluation loop, interleaved over ``rounds`` (medians). The same timing wrapper on every side."""
    out = {name: [] for name in ("raw", "inner _step", "evaluation loop")}
    for _ in range(rounds):
        for name in out:
            sim = raw if name == "raw" else env.base_env
            acc = [0.0]
            undo = _timed_step(sim, acc)
            try:  # the steps' time (the untimed reset before them left out)
                if name == "raw":
                    rate = _raw_steps(raw, raw_actions)[0]
                else:
                    rate = _env_steps(env, env_actions, name)[0]
            finally:
                undo()
            n = len(raw_actions)
            wall = n / rate
            out[name].append((1e6 * acc[0] / n, 1e6 * (wall - acc[0]) / n))
    return {k: (statistics.median(v[0] for v in vals), statistics.median(v[1] for v in vals)) for k, vals in out.items()}


#: the floors: our ``_step`` built up piece by piece on MetaWorld's step (names as printed)
FLOORS = ("action via .numpy()", "+ obs as numpy", "+ output tensors", "+ TensorDicts (= _step)")


def _floor_steps(env, actions: list, upto: int) -> float:
    """Steps/s of our ``_step`` cut after piece ``upto`` of :data:`FLOORS`: 0 reads the action tensor through
    ``.numpy()`` and clips it (what any numpy simulator fed by torch does), 1 adds the goal fill and the float32
    state / object-state arrays, 2 the seven output tensors (``torch.from_numpy``), 3 the two TensorDicts (our
    ``_step`` itself, by its own code)."""
    from torchrl_skills import keys
    from torchrl_skills.envs._common import action_array, flag, float_scalar

    sim = env.base_env
    td = env.reset()
    t = _clock()
    for a in actions:
        td.set("action", a)
        if upto == 3:
            env._step(td)
            continue
        action = np.minimum(np.maximum(action_array(td.get(keys.ACTION)), -1.0), 1.0)
        obs, reward, _, _, info = sim.step(action)
        if upto >= 1:
            state, obj = env._split_obs(env._fill_goal(obs))
        if upto >= 2:
            success = bool(info["success"])
            (torch.from_numpy(state), torch.from_numpy(obj), flag(success), float_scalar(reward), flag(success),
             flag(False), flag(success))
    return len(actions) / (_clock() - t)


def _policy_check(episodes: int) -> None:
    import warnings

    from metaworld.policies import ENV_POLICY_MAP

    from torchrl_skills.envs.metaworld import MetaWorldEnv, metaworld_env_names

    warnings.filterwarnings("ignore", message="Constant")
    total = wins = 0
    for split in ("ML10-train", "ML10-test"):
        for name in metaworld_env_names(split):
            env = MetaWorldEnv(name, split=split, cameras=(), goal_observable=False, terminate_on_success=True, seed=0)
            policy = ENV_POLICY_MAP[name]()
            ok, lengths = 0, []
            for _ in range(episodes):
                td = env.reset()
                for t in range(env.horizon):
                    td["action"] = torch.as_tensor(policy.get_action(env.raw_obs), dtype=torch.float32)
                    td = env.step(td)
                    if td["next", "done"].item():
                        break
                    td = td["next"]
                success = bool(td["next", "success"].item())
                ok += success
                if success:
                    lengths.append(t + 1)
            total += episodes
            wins += ok
            steps = f"{min(lengths)}-{max(lengths)}" if lengths else "-"
            print(f"[policy] {split:10s} {name:26s} {ok}/{episodes} successes, steps to success {steps}")
            env.close()
    print(f"[policy] ML10 total: {wins}/{total}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="pick-place-v3")
    parser.add_argument("--steps", type=int, default=2000, help="steps per round for the step-rate figures")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (median reported; >= 5)")
    parser.add_argument("--frames", type=int, default=100, help="frames per render-quality figure")
    parser.add_argument(
        "--policy-check",
        type=int,
        default=0,
        metavar="EPISODES",
        help="instead: run MetaWorld's scripted policies through the env on the 15 ML10 tasks (state only, "
        "goal hidden in the output; the policy reads env.raw_obs) and print successes",
    )
    parser.add_argument("--state-only", action="store_true", help="only the state-only step rates")
    parser.add_argument("--floors", action="store_true",
                        help="also time our _step built up piece by piece (action via .numpy(), numpy obs, output "
                        "tensors, TensorDicts) against raw MetaWorld, interleaved")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="round timer: this thread's CPU time (default) or wall-clock time")
    args = parser.parse_args()
    if args.rounds < 5:
        parser.error(f"--rounds must be >= 5 (a median of fewer interleaved rounds is noise), got {args.rounds}")
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    torch.set_num_threads(1)
    global _clock
    _clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    if args.policy_check:
        _policy_check(args.policy_check)
        return

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from torchrl_skills.envs.metaworld import MetaWorldEnv, MetaWorldWrapper, _make_variations

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(args.steps, 4)).astype(np.float32)
    actions_t = torch.from_numpy(actions)
    # the per-step action objects, built before any timed loop: numpy rows for MetaWorld, tensors for the wrapper
    raw_actions, env_actions = list(actions), list(actions_t.unbind(0))

    # ---------------------------------------------------------------- step rate, state only
    # the same variation, start state and actions on both sides: identical physics (contacts cost time).
    # Horizons past the round length: no reset inside a timed round on either side.
    variation = _make_variations(args.task, False, 0)[0]
    raw = ALL_V3_ENVIRONMENTS[args.task]()
    raw.set_task(variation)
    raw.max_path_length = args.steps + 1
    env = MetaWorldWrapper(
        ALL_V3_ENVIRONMENTS[args.task](), tasks=[variation], cameras=(), horizon=args.steps + 1, seed=0
    )
    ends = {}

    def raw_side():
        rate, ends["raw"] = _raw_steps(raw, raw_actions)
        return rate

    def env_side(loop):
        def side():
            rate, end = _env_steps(env, env_actions, loop)
            ends["same"] = ends.get("same", True) and bool(np.allclose(end[:36], ends["raw"][:36], atol=1e-9))
            return rate
        return side

    sides = {"raw + torch op": lambda: _raw_steps(raw, raw_actions, touch=actions_t)[0],
             **{loop: env_side(loop) for loop in LOOPS}}
    rates = bracketed_rounds(raw_side, sides, args.rounds)
    r = statistics.median(rates["raw"])
    print(f"[state only] {args.rounds} bracketed rounds x {args.steps} steps ({args.clock} clock), same final state as "
          f"raw: {ends['same']}; {_load()}")
    print(f"[state only] raw metaworld step(): {r:8.1f} steps/s  ({1e3 / r:.3f} ms/step)")
    for loop in sides:
        e = statistics.median(rates[loop]["rates"])
        med, q1, q3 = spread(rates[loop]["overheads_pct"])
        lo, hi = median_ci(rates[loop]["overheads_pct"])
        print(f"[state only] {loop:22s}: {e:8.1f} steps/s  ({1e3 / e:.3f} ms/step)  overhead {med:5.1f}% "
              f"(95% CI of the median {lo:5.1f} to {hi:5.1f}; rounds' 25-75th percentiles {q1:5.1f} to {q3:5.1f})")
    print("[state only] 'raw + torch op' is MetaWorld's own step with one torch tensor indexing (~1 us, result unused) "
          "before each step: what any torch code between two physics steps costs the physics here (the floor of a "
          "torch-based wrapper); 'evaluation loop' is what rollout_episodes runs. Each line's overhead is against the "
          "raw runs just before and after it in each round (benchmarks/_rounds.py)")
    if args.floors:
        floors = bracketed_rounds(lambda: _raw_steps(raw, raw_actions)[0],
                                  {name: partial(_floor_steps, env, env_actions, i) for i, name in enumerate(FLOORS)},
                                  args.rounds)
        for name in FLOORS:
            med, _, _ = spread(floors[name]["overheads_pct"])
            lo, hi = median_ci(floors[name]["overheads_pct"])
            print(f"[floors] {name:24s}: overhead {med:5.1f}% (95% CI of the median {lo:5.1f} to {hi:5.1f}) over raw "
                  f"(bracketed, {args.clock} clock)")
    # where the extra time goes: inside MetaWorld's step (the physics slowed by the code run between two steps)
    # or outside it (our + torchrl's code, run with cold caches), against the stubbed floor printed next
    split = _where_time_goes(raw, env, raw_actions, env_actions, args.rounds)
    raw_in = split["raw"][0]
    for name, (inside, outside) in split.items():
        print(f"[where the time goes] {name:16s}: inside MetaWorld's step {inside:6.1f} us/step "
              f"({inside - raw_in:+6.1f} vs raw), outside it {outside:6.1f} us/step ({args.clock} clock)")
    # the same loops with MetaWorld's step replaced by a stub returning a fixed step output: the wrapper's and
    # torchrl's own time per step (warm caches: a floor, far less noisy than a difference of two rates)
    fixed = env.base_env.step(actions[0])
    env.base_env.step = lambda action: fixed  # shadows the method on this instance only
    stub = {loop: [] for loop in LOOPS}
    for _ in range(args.rounds):
        for loop in LOOPS:
            stub[loop].append(1e6 / _env_steps(env, env_actions, loop)[0])
    print(f"[physics stubbed] us per step: " + ", ".join(f"{k} {statistics.median(v):.0f}" for k, v in stub.items())
          + f"; raw step {1e6 / r:.0f} us; {_load()}")
    env.close()
    if args.state_only:
        return

    # ---------------------------------------------------------------- reset time
    n_reset = 20
    env = MetaWorldEnv(args.task, cameras=(), seed=0)
    env.reset()
    t = time.perf_counter()
    for _ in range(n_reset):
        env.reset()
    print(f"[reset] MetaWorldEnv.reset (new variation, state only): {1e3 * (time.perf_counter() - t) / n_reset:.1f} ms")
    t = time.perf_counter()
    for _ in range(n_reset):
        raw.reset()
    print(f"[reset] raw metaworld reset: {1e3 * (time.perf_counter() - t) / n_reset:.1f} ms; {_load()}")
    env.close()

    # ---------------------------------------------------------------- frames
    # both qualities live side by side and are timed in alternating blocks, so load spikes hit both
    for size in (64, 128):
        envs = {
            q: MetaWorldEnv(args.task, cameras=("corner",), image_size=size, render_quality=q, seed=0)
            for q in ("default", "fast")
        }
        times = {q: [] for q in envs}
        for q, e in envs.items():
            e.reset()
        for _ in range(max(1, args.frames // 10)):
            for q, e in envs.items():
                e.render_camera("corner")  # context switch outside the timed block
                t = time.perf_counter()
                for _ in range(10):
                    e.render_camera("corner")
                times[q].append((time.perf_counter() - t) / 10)
        for q in envs:
            print(f"[render] corner {size}x{size} quality={q}: {1e3 * statistics.median(times[q]):.1f} ms/frame")
        print(
            f"[render] {size}x{size} default / fast: {statistics.median(times['default']) / statistics.median(times['fast']):.1f}x"
        )
        if size == 64:
            a = torch.from_numpy(envs["fast"].render_camera("corner")).float()
            b = torch.from_numpy(envs["default"].render_camera("corner")).float()
            print(f"[render] fast vs default 64x64 frame: mean |diff| {(a - b).abs().mean():.2f}/255")
        for e in envs.values():
            e.close()

    # ---------------------------------------------------------------- full step with one 64x64 camera
    env = MetaWorldEnv(args.task, cameras=("corner",), horizon=args.steps + 1, seed=0)
    n = min(300, args.steps)  # at most 300 frames (the actions drawn above: --steps of them)
    # wall clock: rendering may run in other threads (a software GL's workers)
    rate, _ = _env_steps(env, env_actions[:n], "step_and_maybe_reset", clock=time.perf_counter)
    print(f"[pixels] MetaWorldEnv step with corner 64x64 (fast): {rate:.1f} steps/s ({1e3 / rate:.1f} ms/step); {_load()}")
    env.close()


if __name__ == "__main__":
    main()
