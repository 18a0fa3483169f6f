"""Benchmark of the paper-A skill model: acting latency and training throughput. Prints figures.

1. Acting latency per step at history length t (default 600, LIBERO's horizon): our actor carries the π^K, π^Z
   and π^A recurrent states in the tensordict (O(1) per step) vs re-running the three networks over the whole
   history at every step, as the reference code (DEPS) acts. Both use the same per-step features (the image
   encoder costs the same in both and is timed separately), so the ratio isolates the recurrent part.
2. Training throughput of ParameterizedSkillLoss (forward + backward + Adam step) in episode-steps/s.

Every figure is the best of ``--repeats`` timed calls, so that other jobs on a shared machine inflate it less.

Sizes: "cpu" (small conv camera, widths 128) and "paper" (ResNet-18 trunk on two 128×128 cameras, widths 1024,
Appendix C.1). On a CPU the paper size is run at a tiny batch; it is meant for a GPU.

Usage:
    python benchmarks/bench_skills.py [--sizes cpu,paper] [--t 600] [--repeats 20] [--threads 2]
        [--acting-threads 1] [--skip-training]
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.skills import SkillModelConfig, make_skill_model
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss
from torchrl_skills.testing.nets import tiny_skill_batch

SIZES = {
    "cpu": dict(
        image_keys=(keys.IMAGE,), camera="conv", camera_dim=64, num_tasks=10, q_hidden=128, q_layers=2,
        q_head_hidden=(128,), prior_hidden=128, prior_layers=2, prior_head_hidden=(128,), lstm_hidden=128,
        subpolicy_mlp=(128,), n_components=5,
    ),
    "paper": dict(num_tasks=90),
}
IMAGE_SIZE = {"cpu": 64, "paper": 128}
TRAIN_BATCH = {"cpu": (3, 100), "paper": (1, 32)}


def _timeit(fn, repeats: int) -> float:
    """Best-of-``repeats`` wall time of one call (robust to other jobs on a shared machine)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@torch.no_grad()
def bench_acting(size: str, t: int, repeats: int) -> dict:
    torch.manual_seed(0)
    cfg = SkillModelConfig(**SIZES[size])
    model = make_skill_model(cfg).eval()
    hist = tiny_skill_batch(1, t, config=cfg, image_size=IMAGE_SIZE[size])
    step0 = hist[:, 0].clone()
    # The per-step features are the same for both methods (the image encoder runs once per new frame);
    # random features of the right size stand in for them so the history needs no 600-frame CNN pass.
    hist[keys.FEATURE] = torch.randn(1, t, model.encoder.feature_dim)
    z = torch.randn(1, t, cfg.param_dim)
    hist[keys.SKILL_PARAM] = z
    hist[keys.SKILL_INDEX] = torch.zeros(1, t, dtype=torch.long)

    # carried state: warm the states up to step t-1, then time one step
    cur = hist[:, 0].clone()
    for i in range(t - 1):
        nxt = hist[:, i + 1].clone()
        for m in (model.pi_k, model.pi_z, model.pi_a):
            m(cur)
        nxt[keys.RECURRENT_STATE] = cur["next", keys.RECURRENT_STATE]
        cur = nxt

    def carried():
        step = cur.clone()
        for m in (model.pi_k, model.pi_z, model.pi_a):
            m(step)

    def rerun():
        with set_recurrent_mode(True):
            seq = hist.clone()
            for m in (model.pi_k, model.pi_z, model.pi_a):
                m(seq)
            return seq[:, -1]

    def encode():
        model.encoder(step0.clone())

    t_carried = _timeit(carried, repeats)
    t_rerun = _timeit(rerun, max(2, repeats // 4))
    t_enc = _timeit(encode, repeats)
    return {"carried_ms": 1e3 * t_carried, "rerun_ms": 1e3 * t_rerun, "speedup": t_rerun / t_carried,
            "encoder_ms": 1e3 * t_enc}


def bench_training(size: str, repeats: int) -> dict:
    torch.manual_seed(0)
    cfg = SkillModelConfig(**SIZES[size])
    model = make_skill_model(cfg)
    B, T = TRAIN_BATCH[size]
    td = tiny_skill_batch(B, T, config=cfg, image_size=IMAGE_SIZE[size])
    loss = ParameterizedSkillLoss.from_model(model)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)

    def step():
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()

    dt = _timeit(step, repeats)
    n_params = sum(p.numel() for p in model.parameters())
    valid = int(td[keys.MASK].sum())
    return {"batch": f"{B}x{T}", "step_s": dt, "episode_steps_per_s": valid / dt, "params_M": n_params / 1e6}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="cpu,paper")
    p.add_argument("--t", type=int, default=600)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--train-repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--acting-threads", type=int, default=1,
                   help="torch threads for acting (batch-1 steps are latency-bound; 1 thread is fastest on a busy CPU)")
    p.add_argument("--skip-training", action="store_true")
    args = p.parse_args()
    print(f"torch {torch.__version__}, acting threads {args.acting_threads}, training threads {args.threads}, cpu")
    for size in args.sizes.split(","):
        torch.set_num_threads(args.acting_threads)
        a = bench_acting(size, args.t, args.repeats)
        print(
            f"[{size}] acting at t={args.t}: carried state {a['carried_ms']:.2f} ms/step, "
            f"re-run over history {a['rerun_ms']:.1f} ms/step, speedup {a['speedup']:.0f}x "
            f"(image encoder, same for both: {a['encoder_ms']:.2f} ms/step)"
        )
        if args.skip_training:
            continue
        torch.set_num_threads(args.threads)
        tr = bench_training(size, args.train_repeats)
        print(
            f"[{size}] training: batch {tr['batch']}, {tr['step_s']:.3f} s/step, "
            f"{tr['episode_steps_per_s']:.3g} episode-steps/s, {tr['params_M']:.1f} M parameters"
        )


if __name__ == "__main__":
    main()
