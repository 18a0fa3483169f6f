"""Evaluation throughput with 1 and 2 workers (issue 12): the cpu Table-1 evaluation, state only and two 64² cameras.

The cpu Table-1 evaluation is ``skills-pipeline --preset cpu``'s: the cpu-size skill actor (K=6, state + 23-d slot
object state + task embedding), 20 rollouts per held-out task, each capped at the task's horizon, success ends an
episode. The weights do not change the cost much (most cpu rollouts fail and run to the horizon), so the actor is a
fresh cpu-size model; ``--checkpoint`` evaluates a trained one instead. The camera figure uses the same actor
driving an env that also renders two 64² cameras (the frames are rendered, not read by this actor: a render-bound
evaluation's cost).

Rounds alternate workers=1 and workers=2 in one process (the machine is shared: only ratios measured side by side
mean something); each round evaluates ``--episodes`` rollouts of each task. The pools start before the first timed
round (their start-up is printed separately). Both settings run the same episodes (rollout i from a seed of
(seed, i)), and the script checks that they agree episode for episode.

    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py [--episodes 20] [--rounds 3] [--tasks LiftHigh,...]
        [--cameras] [--backend process|ray] [--checkpoint runs/skills-pipeline/pretrain/...]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from functools import partial

import torch


def _load() -> str:
    return "load avg " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20, help="rollouts per task per round (Table 1: 20)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of 1 and 2 workers (median)")
    parser.add_argument("--tasks", default="LiftHigh,PickPlaceCanToBreadBin", help="held-out robosuite tasks (the cpu preset's)")
    parser.add_argument("--max-steps", type=int, default=0, help="step cap (0: the task's horizon)")
    parser.add_argument("--cameras", action="store_true", help="also render two 64x64 cameras per step")
    parser.add_argument("--backend", default="process", choices=["process", "ray"])
    parser.add_argument("--checkpoint", default="", help="a pretrain-skills checkpoint (default: a fresh cpu-size model)")
    parser.add_argument("--json", default="", help="also write the figures to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from torchrl_skills.evaluation.distributed import ShardedEvaluator
    from torchrl_skills.modules.skills import make_skill_actor, make_skill_model
    from torchrl_skills.recipes import skills_pipeline
    from torchrl_skills.recipes.cli import make_config
    from torchrl_skills.recipes.finetune_skills import load_skill_model
    from torchrl_skills.training import make_eval_env

    cfg = make_config("skills-pipeline", "cpu")
    tasks = [t if "/" in t else f"robosuite/{t}" for t in args.tasks.split(",")]
    if args.cameras:
        cfg.collect.cameras, cfg.collect.image_size = ["agentview", "robot0_eye_in_hand"], 64
    if args.checkpoint:
        model, _ = load_skill_model(args.checkpoint)
    else:
        torch.manual_seed(0)
        model = make_skill_model(cfg.skill_model)
    actor = make_skill_actor(model, deterministic=True)
    train = len(cfg.collect.train_tasks)
    evals = []
    for j, task in enumerate(tasks):
        ev = skills_pipeline._eval_cfg(cfg, task)
        if args.max_steps:
            ev.max_steps = args.max_steps
        evals.append((task, ev, partial(make_eval_env, ev, task_id=min(train + j, cfg.skill_model.num_tasks - 1))))

    t0 = time.perf_counter()
    evaluators = {w: [ShardedEvaluator(make, workers=w, backend=args.backend) for _, _, make in evals] for w in (1, 2)}
    for w in (1, 2):  # warm-up: start the pool, build each worker's envs (not timed in the rounds)
        for (task, ev, _), evaluator in zip(evals, evaluators[w]):
            evaluator.evaluate(actor, 2 * w, seed=ev.seed, max_steps=5)
    startup = time.perf_counter() - t0
    print(f"[setup] tasks {tasks}, {args.episodes} rollouts each, max_steps "
          f"{[ev.max_steps for _, ev, _ in evals]}, cameras {cfg.collect.cameras or 'none'}, backend {args.backend}; "
          f"pool start + env builds {startup:.1f} s; {_load()}")
    times = {1: [], 2: []}
    steps = {1: [], 2: []}
    results = {1: None, 2: None}
    for r in range(args.rounds):
        for w in (1, 2):
            t = time.perf_counter()
            res = [evaluator.evaluate(actor, args.episodes, seed=ev.seed, max_steps=ev.max_steps)
                   for (_, ev, _), evaluator in zip(evals, evaluators[w])]
            times[w].append(time.perf_counter() - t)
            steps[w].append(sum(int(x.length.sum()) for x in res))
            results[w] = [(x.success.tolist(), x.length.tolist()) for x in res]
        print(f"[round {r + 1}] 1 worker {times[1][-1]:.1f} s, 2 workers {times[2][-1]:.1f} s; {_load()}")
    same = results[1] == results[2]
    med = {w: statistics.median(times[w]) for w in (1, 2)}
    rate = {w: statistics.median(s / t for s, t in zip(steps[w], times[w])) for w in (1, 2)}
    speedup = statistics.median(a / b for a, b in zip(times[1], times[2]))
    success = [sum(s) / len(s) for s, _ in results[1]]
    print(f"[evaluation] {len(tasks)} tasks x {args.episodes} rollouts = {steps[1][-1]} env steps per round; "
          f"same episodes with 1 and 2 workers: {same}; success per task {success}")
    print(f"[evaluation] 1 worker: {med[1]:.1f} s per round, {rate[1]:.0f} env-steps/s")
    print(f"[evaluation] 2 workers: {med[2]:.1f} s per round, {rate[2]:.0f} env-steps/s")
    print(f"[evaluation] speed-up of 2 workers over 1 (median of per-round ratios): {speedup:.2f}x; {_load()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"tasks": tasks, "episodes": args.episodes, "cameras": cfg.collect.cameras, "backend": args.backend,
                       "startup_s": startup, "seconds": times, "env_steps": steps, "steps_per_s": rate,
                       "speedup": speedup, "same_episodes": same, "loadavg": os.getloadavg()}, f, indent=1)
    for group in evaluators.values():
        for evaluator in group:
            evaluator.close()


if __name__ == "__main__":
    main()
