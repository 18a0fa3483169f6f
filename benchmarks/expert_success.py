"""Measure the scripted experts' success: episodes, successes, mean length, per task / noise / variation.

Runs every expert in a state-only env (no rendering), each episode seeded as collect-demos seeds it,
and prints a table (and optionally writes JSON).

    python benchmarks/expert_success.py                                 # Paper A's robosuite suite (12 tasks), 20 episodes, no noise
    python benchmarks/expert_success.py --split test                    # its held-out variations only
    python benchmarks/expert_success.py --tasks robosuite/Lift --noise 0.05 0.2 0.4 0.8 1.6 3.2
    python benchmarks/expert_success.py --variation diverse --episodes 20
    python benchmarks/expert_success.py --tasks metaworld/reach-v3 metaworld/pick-place-v3 --episodes 20
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def measure(task: str, episodes: int, noise: float, variation, seed: int, task_index: int) -> dict:
    from torchrl_skills.envs import make_env
    from torchrl_skills.envs.collect import collect_episodes
    from torchrl_skills.envs.experts import make_expert, episode_seed

    from torchrl_skills.utils import seed_everything

    seed_everything(episode_seed(seed, task_index))
    env = make_env(task, cameras=(), seed=episode_seed(seed, task_index))  # seeds object sizes (Lift's cube)
    try:
        expert = make_expert(env, variation=variation, seed=episode_seed(seed, task_index), noise=noise)
        t0 = time.perf_counter()
        styles = {}

        def count(info):
            styles.setdefault(info["style"], [0, 0])
            styles[info["style"]][0] += 1
            styles[info["style"]][1] += int(info["success"])

        res = collect_episodes(env, expert, episodes, success_only=False, seed=(seed, task_index),
                               callback=lambda td, info: None, on_attempt=count)
        wall = time.perf_counter() - t0
    finally:
        env.close()
    row = {"task": task, "noise": noise, "variation": variation or "none", **res.summary(), "wall_s": round(wall, 1)}
    row["max_length"] = max(res.lengths) if res.lengths else None
    row["by_style"] = {k: f"{v[1]}/{v[0]}" for k, v in sorted(styles.items())}
    return row


def main(argv=None) -> list[dict]:
    from torchrl_skills.envs.registry import PAPER_A_SUITE, get_task

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="*", default=None, help="registry names (default: PAPER_A_SUITE, train then test)")
    p.add_argument("--split", choices=["train", "test"], default=None, help="only this split of PAPER_A_SUITE")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--noise", type=float, nargs="*", default=[0.0], help="action-noise stds to sweep")
    p.add_argument("--variation", default="none", help="none | diverse | careful | hasty | hesitant | sloppy")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    splits = [args.split] if args.split else ["train", "test"]
    tasks = args.tasks or [t for s in splits for t in PAPER_A_SUITE[s]]
    variation = None if args.variation == "none" else args.variation
    rows = []
    print(f"{'task':32s} {'split':>5s} {'noise':>5s} {'variation':>9s} {'succ':>7s} {'rate':>5s} {'len(succ)':>9s} {'max':>4s} {'hor':>4s} {'steps/s':>7s}  by style")
    for j, task in enumerate(tasks):
        for sigma in args.noise:
            row = measure(task, args.episodes, sigma, variation, args.seed, j)
            rows.append(row)
            row["split"] = ",".join(get_task(task).splits)
            row["horizon"] = get_task(task).horizon
            print(f"{task:32s} {row['split']:>5s} {sigma:5.2f} {row['variation']:>9s} {row['successes']:>3d}/{row['attempts']:<3d} "
                  f"{row['success_rate']:5.2f} {row['mean_success_length'] or float('nan'):9.1f} {row['max_length']:4d} {row['horizon']:4d} "
                  f"{row['steps_per_second']:7.0f}  {row['by_style'] if variation else ''}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
