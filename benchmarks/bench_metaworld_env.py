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


def _inner_steps(env, n: int, actions: torch.Tensor) -> float:
    """Our ``_step`` alone (MetaWorld step + building the output), without torchrl's step machinery."""
    td = env.reset()
    t = time.perf_counter()
    for i in range(n):
        if env._elapsed >= env.horizon:
            td = env.reset()
        td["action"] = actions[i]
        env._step(td)
    return n / (time.perf_counter() - t)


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
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=100, help="frames per render-quality figure")
    parser.add_argument(
        "--policy-check",
        type=int,
        default=0,
        metavar="EPISODES",
        help="instead: run MetaWorld's scripted policies through the env on the 15 ML10 tasks (state only, "
        "goal hidden in the output; the policy reads env.raw_obs) and print successes",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.policy_check:
        _policy_check(args.policy_check)
        return

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from torchrl_skills.envs.metaworld import MetaWorldEnv, MetaWorldWrapper, _make_variations

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(args.steps, 4)).astype(np.float32)
    actions_t = torch.from_numpy(actions)

    # ---------------------------------------------------------------- step rate, state only
    # the same variation, start state and actions on both sides: identical physics (contacts cost time)
    variation = _make_variations(args.task, False, 0)[0]
    raw = ALL_V3_ENVIRONMENTS[args.task]()
    raw.set_task(variation)
    env = MetaWorldWrapper(ALL_V3_ENVIRONMENTS[args.task](), tasks=[variation], cameras=(), seed=0)
    raw_rates, env_rates, inner_rates = [], [], []
    for _ in range(args.rounds):
        raw_rates.append(_raw_steps(raw, args.steps, actions))
        env_rates.append(_env_steps(env, args.steps, actions_t))
        inner_rates.append(_inner_steps(env, args.steps, actions_t))
    r, e, i = (statistics.median(x) for x in (raw_rates, env_rates, inner_rates))
    print(f"[state only] raw metaworld step(): {r:8.1f} steps/s  ({1e3 / r:.3f} ms/step)")
    print(f"[state only] MetaWorldWrapper._step (our code + metaworld): {i:8.1f} steps/s  ({1e3 / i:.3f} ms/step)")
    print(f"[state only] env.step_and_maybe_reset (+ torchrl machinery): {e:8.1f} steps/s  ({1e3 / e:.3f} ms/step)")
    print(f"[state only] overhead of our _step over raw: {100 * (r / i - 1):.1f}% time per step")
    print(f"[state only] overhead of step_and_maybe_reset over raw: {100 * (r / e - 1):.1f}% time per step")

    # ---------------------------------------------------------------- reset time
    n_reset = 20
    env.close()
    env = MetaWorldEnv(args.task, cameras=(), seed=0)
    env.reset()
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
    env = MetaWorldEnv(args.task, cameras=("corner",), seed=0)
    n = 300
    rate = _env_steps(env, n, actions_t[:n])
    print(f"[pixels] MetaWorldEnv step with corner 64x64 (fast): {rate:.1f} steps/s ({1e3 / rate:.1f} ms/step)")
    env.close()


if __name__ == "__main__":
    main()
