"""Pretraining throughput of Paper B's objectives on CPU: frames per second of training.

Each objective trains a FitVid encoder (``FITVID_PRESETS[--preset]``) with Adam for ``--steps`` steps
on a synthetic ``[B, T]`` batch of 64x64 uint8 video windows (``--batch`` windows x ``--length``
steps; the data's content does not change the cost). One step = forward, backward, optimizer step.
"Frames/s" counts the frames that go through the encoder per second:

* ``beta_vae``: every frame of the batch (B * T), each also decoded;
* ``forward_prediction`` / ``forward_prediction+actions``: the B * (T - 5) source frames, each decoding its t+5 frame;
* ``tcn``: 4 frames per quadruple, ``--tcn-per-video`` quadruples per window.

The objectives are measured interleaved in rounds (the machine is shared, so compare figures from one
run only); the figure is the median over rounds. ``--paper`` adds one beta-VAE line at the paper size.

    python benchmarks/bench_pretraining.py [--preset cpu] [--steps 5] [--rounds 3] [--threads 2] [--paper]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.modules import FITVID_PRESETS, FitVidDecoder, FitVidEncoder
from torchrl_skills.objectives import BetaVAELoss, ForwardPredictionLoss, TCNLoss

HORIZON = 5
ACTION_DIM = 4


def _build(objective: str, preset: dict, size: int, tcn_per_video: int):
    enc = FitVidEncoder(**preset, image_size=size, variational=objective != "tcn")
    if objective == "tcn":
        return TCNLoss(enc, num_per_video=tcn_per_video)
    if objective == "beta_vae":
        return BetaVAELoss(enc, FitVidDecoder(**preset, image_size=size))
    cond = HORIZON * ACTION_DIM if objective.endswith("actions") else 0
    return ForwardPredictionLoss(
        enc, FitVidDecoder(**preset, image_size=size, cond_dim=cond), horizon=HORIZON, condition_on_actions=bool(cond)
    )


def _frames_per_step(objective: str, B: int, T: int, tcn_per_video: int) -> int:
    if objective == "beta_vae":
        return B * T
    if objective == "tcn":
        return 4 * B * tcn_per_video
    return B * (T - HORIZON)


def _time_steps(loss, td, steps: int) -> float:
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    from torchrl_skills.training import sum_losses

    def one():
        total = sum_losses(loss(td))
        opt.zero_grad()
        total.backward()
        opt.step()
    one()  # warm-up
    t = time.perf_counter()
    for _ in range(steps):
        one()
    return (time.perf_counter() - t) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(FITVID_PRESETS))
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--batch", type=int, default=4, help="windows per batch (B)")
    parser.add_argument("--length", type=int, default=16, help="steps per window (T)")
    parser.add_argument("--tcn-per-video", type=int, default=4)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--paper", action="store_true", help="also time beta_vae at the paper size")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, T, S = args.batch, args.length, args.size
    td = TensorDict(
        {keys.IMAGE: torch.randint(0, 256, (B, T, 3, S, S), dtype=torch.uint8), keys.ACTION: torch.randn(B, T, ACTION_DIM)},
        [B, T],
    )
    objectives = ["beta_vae", "forward_prediction", "forward_prediction+actions", "tcn"]
    preset = FITVID_PRESETS[args.preset]
    losses = {o: _build(o, preset, S, args.tcn_per_video) for o in objectives}
    n_params = sum(p.numel() for p in losses["beta_vae"].encoder.parameters())
    print(f"torch {torch.__version__}, {args.threads} thread(s); preset {args.preset} {preset}; "
          f"encoder {n_params / 1e6:.2f} M params; batch {B} x {T} of {S}x{S}; {args.steps} steps x {args.rounds} rounds")
    times = {o: [] for o in objectives}
    for _ in range(args.rounds):
        for o in objectives:
            times[o].append(_time_steps(losses[o], td, args.steps))
    for o in objectives:
        step = statistics.median(times[o])
        frames = _frames_per_step(o, B, T, args.tcn_per_video)
        print(f"{o:28s} {args.preset:6s} {frames:4d} frames/step  {step * 1000:8.1f} ms/step  {frames / step:8.1f} frames/s")
    if args.paper:
        paper = FITVID_PRESETS["paper"]
        loss = _build("beta_vae", paper, S, args.tcn_per_video)
        n_params = sum(p.numel() for p in loss.encoder.parameters())
        step = _time_steps(loss, td, max(1, args.steps // 2))
        frames = _frames_per_step("beta_vae", B, T, args.tcn_per_video)
        print(f"{'beta_vae':28s} {'paper':6s} {frames:4d} frames/step  {step * 1000:8.1f} ms/step  "
              f"{frames / step:8.1f} frames/s  (encoder {n_params / 1e6:.2f} M params)")


if __name__ == "__main__":
    main()
