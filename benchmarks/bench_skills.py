"""Benchmark of the paper-A skill model: acting latency and training throughput. Prints figures.

1. Acting latency per step at history length t (default 600, LIBERO's horizon): our actor carries the π^K, π^Z
   and π^A recurrent states in the tensordict (O(1) per step) vs re-running the three networks over the whole
   history at every step, as the reference code (DEPS) acts. Both use the same per-step features (the image
   encoder costs the same in both and is timed separately), so the ratio isolates the recurrent part.
2. Training throughput of ParameterizedSkillLoss (forward + backward + Adam step) in episode-steps/s.
3. Training step against the reference code's networks at matched sizes (``--vs-reference``): our loss and a plain
   re-implementation of DEPS's step (:class:`RefDEPSStep`: padded bidirectional GRU q, causal GRU π^K / π^Z with
   the language joining after the GRU, the Markov compressed π^A evaluated for every skill, NLL weighted by q(k),
   ``kl_div(log_target=True)``, the MSE z term and the argmax norm penalty) on the same per-step features. Both
   start from the feature (the camera features are a 64-d-per-camera input, the ResNet trunks cost the same on
   both sides and are left out), at batch ``--ref-batch`` (default 8 × 150, one row 2 steps shorter). The two
   steps are timed interleaved in one process, ``--train-repeats`` rounds; the ratio is the reference's best
   time over ours.

Every figure is the best of ``--repeats`` timed calls, so that other jobs on a shared machine inflate it less.

Sizes: "cpu" (small conv camera, widths 128) and "paper" (ResNet-18 trunk on two 128×128 cameras, widths 1024,
Appendix C.1). On a CPU the paper size is run at a tiny batch; it is meant for a GPU.

Usage:
    python benchmarks/bench_skills.py [--sizes cpu,paper] [--t 600] [--repeats 20] [--threads 2]
        [--acting-threads 1] [--skip-training] [--vs-reference] [--ref-batch 8x150] [--profile]
"""
from __future__ import annotations

import argparse
import os
import time

import torch
import torch.nn.functional as F
from torch import nn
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
    "tiny": dict(  # for the script's test only
        image_keys=(keys.IMAGE,), camera="conv", camera_dim=8, num_tasks=3, q_hidden=8, q_layers=1,
        q_head_hidden=(8,), prior_hidden=8, prior_layers=1, prior_head_hidden=(8,), compression_hidden=(8,),
        subpolicy_mlp=(8,), markov_w_hidden=8, task_embed_dim=4,
    ),
}
IMAGE_SIZE = {"cpu": 64, "paper": 128, "tiny": 16}
TRAIN_BATCH = {"cpu": (3, 100), "paper": (1, 32), "tiny": (2, 6)}


def _adam_step(loss, td, lr: float = 3e-4):
    """One training step of ``loss`` on ``td`` (forward, backward of the summed ``loss_*`` terms, Adam), as a closure."""
    from torchrl_skills.utils.training import sum_losses

    opt = torch.optim.Adam(loss.parameters(), lr=lr)

    def step():
        total = sum_losses(loss(td))
        opt.zero_grad()
        total.backward()
        opt.step()

    return step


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
    step = _adam_step(loss, td)

    dt = _timeit(step, repeats)
    n_params = sum(p.numel() for p in model.parameters())
    valid = int(td[keys.MASK].sum())
    return {"batch": f"{B}x{T}", "step_s": dt, "episode_steps_per_s": valid / dt, "params_M": n_params / 1e6}


def _mlp(i: int, o: int, hidden, act=nn.ReLU) -> nn.Sequential:
    layers, last = [], i
    for h in hidden:
        layers += [nn.Linear(last, h), act()]
        last = h
    return nn.Sequential(*layers, nn.Linear(last, o))


class RefDEPSStep(nn.Module):
    """A plain re-implementation of the reference code's (DEPS) networks and loss, for timing only.

    Inputs are the per-step feature ``[B, T, F]`` (cameras + proprio + language, the language last), the proprio
    ``[B, T, S]``, the action ``[B, T, 7]`` and the mask. Sizes follow a :class:`SkillModelConfig` so that both
    sides have the same layers and widths. Padding is run through the GRUs (no packing), as DEPS pads its batch.
    """

    def __init__(self, cfg: SkillModelConfig, feature_dim: int) -> None:
        super().__init__()
        K, Z, H, L, A = cfg.num_skills, cfg.param_dim, cfg.q_hidden, cfg.q_layers, cfg.action_dim
        self.K, self.Z, self.S, self.lang, self.arm = K, Z, cfg.subpolicy_state_dim, cfg.task_dim, cfg.arm_dim
        self.q_gru = nn.GRU(feature_dim + A, H, L, batch_first=True, bidirectional=True)
        self.q_logits = _mlp(2 * H, K, cfg.q_head_hidden)
        self.q_z = _mlp(2 * H, K * Z, cfg.q_head_hidden)
        P = cfg.prior_hidden
        self.k_gru = nn.GRU(feature_dim - self.lang, P, cfg.prior_layers, batch_first=True)
        self.k_head = _mlp(P + self.lang, K, cfg.prior_head_hidden)
        self.z_gru = nn.GRU(feature_dim - self.lang, P, cfg.prior_layers, batch_first=True)
        self.z_head = _mlp(P + self.lang, 2 * K * Z, cfg.prior_head_hidden)
        self.w = _mlp(Z, cfg.markov_dim * (self.S + 1), (cfg.markov_w_hidden,))
        comp = cfg.compression_hidden
        self.compression = _mlp(cfg.markov_dim + Z, comp[-1], comp[:-1], act=nn.Tanh)
        M = cfg.n_components
        self.M = M
        self.head = _mlp(comp[-1], M * (1 + 2 * self.arm) + 2, cfg.subpolicy_mlp)

    def forward(self, feat, state, action, mask):
        B, T, _ = feat.shape
        K, Z, M, Ad = self.K, self.Z, self.M, self.arm
        m = mask.float()
        n = m.sum()
        h, _ = self.q_gru(torch.cat([feat, action], -1))
        q_logp = F.log_softmax(self.q_logits(h), -1)  # [B, T, K]
        z_t = self.q_z(h).view(B, T, K, Z)
        z_q = (z_t * m[..., None, None]).sum(1) / m.sum(1).clamp_min(1)[:, None, None]  # [B, K, Z]
        lang = feat[..., -self.lang:]
        hk, _ = self.k_gru(feat[..., :-self.lang])
        p_logp = F.log_softmax(self.k_head(torch.cat([hk, lang], -1)), -1)
        hz, _ = self.z_gru(feat[..., :-self.lang])
        p_z = self.z_head(torch.cat([hz, lang], -1)).view(B, T, K, 2 * Z)[..., :Z]
        z = (z_q + torch.randn_like(z_q) / 100).unsqueeze(1).expand(B, T, K, Z)
        s1 = torch.cat([state, torch.ones_like(state[..., :1])], -1).unsqueeze(2)  # [B, T, 1, S+1]
        w = self.w(z).view(B, T, K, -1, self.S + 1)
        c = torch.tanh((w * s1.unsqueeze(-2)).sum(-1))
        out = self.head(self.compression(torch.cat([c, z], -1)))  # [B, T, K, ...]
        logits, loc = out[..., :M], out[..., M:M + M * Ad].unflatten(-1, (M, Ad))
        scale = F.softplus(out[..., M + M * Ad:M + 2 * M * Ad].unflatten(-1, (M, Ad))) + 1e-4
        arm, grip = action[..., :Ad], (action[..., Ad] > 0).long()
        comp = torch.distributions.Normal(loc, scale).log_prob(arm[:, :, None, None]).sum(-1)
        logp_arm = torch.logsumexp(F.log_softmax(logits, -1) + comp, -1)
        g = F.log_softmax(out[..., M + 2 * M * Ad:], -1)
        logp_a = logp_arm + g.gather(-1, grip[:, :, None, None].expand(B, T, K, 1)).squeeze(-1)
        q = q_logp.exp()
        nll = -((q * logp_a).sum(-1) * m).sum() / n
        kl = (F.kl_div(p_logp, q_logp, log_target=True, reduction="none").sum(-1) * m).sum() / n
        mse = ((q.detach() * ((p_z - z_q.unsqueeze(1)) ** 2).mean(-1)).sum(-1) * m).sum() / n
        z_star = z_q.unsqueeze(1).expand(B, T, K, Z).gather(2, q.argmax(-1)[..., None, None].expand(B, T, 1, Z))
        norm = ((z_star.squeeze(2) ** 2).sum(-1) * m).sum() / n
        return nll + 0.1 * kl + 0.01 * mse + 0.1 * norm


def ref_config(size: str) -> SkillModelConfig:
    """The features-only config of ``size``: the cameras' 64-d features stand in as an object-state input."""
    base = dict(SIZES[size])
    n_cams = len(base.pop("image_keys", (keys.IMAGE, keys.WRIST_IMAGE)))
    base.pop("camera", None)
    cam_dim = base.pop("camera_dim", 64)
    return SkillModelConfig(**base, image_keys=(), object_state_dim=n_cams * cam_dim)


def bench_vs_reference(size: str, batch: tuple[int, int], repeats: int, profile: bool = False) -> dict:
    torch.manual_seed(0)
    cfg = ref_config(size)
    if not cfg.num_tasks:
        cfg.num_tasks = 10
    model = make_skill_model(cfg)
    B, T = batch
    td = tiny_skill_batch(B, T, config=cfg)
    loss = ParameterizedSkillLoss.from_model(model)
    fdim = model.encoder.feature_dim
    ref = RefDEPSStep(cfg, fdim)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=3e-4)
    feat = torch.randn(B, T, fdim)
    state, action, mask = td[keys.STATE], td[keys.ACTION], td[keys.MASK]

    ours = _adam_step(loss, td)

    def reference():
        total = ref(feat, state, action, mask)
        ref_opt.zero_grad()
        total.backward()
        ref_opt.step()

    fns = {"ours": ours, "reference": reference}
    for fn in fns.values():
        fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):  # interleaved, so that load swings hit both
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    res = {k: min(v) for k, v in times.items()}
    res["ratio"] = res["reference"] / res["ours"]
    res["params_ours_M"] = sum(p.numel() for p in model.parameters()) / 1e6
    res["params_ref_M"] = sum(p.numel() for p in ref.parameters()) / 1e6
    if profile:
        from torch.profiler import ProfilerActivity, profile as tprofile, record_function

        with tprofile(activities=[ProfilerActivity.CPU]) as prof:
            with record_function("our_step"):
                ours()
        res["profile"] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    return res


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
    p.add_argument("--skip-acting", action="store_true")
    p.add_argument("--vs-reference", action="store_true",
                   help="time our training step against RefDEPSStep (the reference code's networks), interleaved")
    p.add_argument("--ref-batch", default="8x150", help="B x T of the --vs-reference step")
    p.add_argument("--profile", action="store_true", help="print torch.profiler's top ops of our --vs-reference step")
    args = p.parse_args()
    print(f"torch {torch.__version__}, acting threads {args.acting_threads}, training threads {args.threads}, cpu, "
          f"load average {os.getloadavg()[0]:.2f}")
    for size in args.sizes.split(","):
        if args.vs_reference:
            torch.set_num_threads(args.threads)
            B, T = (int(v) for v in args.ref_batch.lower().split("x"))
            r = bench_vs_reference(size, (B, T), args.train_repeats, args.profile)
            print(f"[{size}] training step vs reference (features in, batch {B}x{T}, best of {args.train_repeats} "
                  f"interleaved): ours {r['ours']:.3f} s, reference "
                  f"{r['reference']:.3f} s, ratio {r['ratio']:.2f}x ({r['params_ours_M']:.1f} M vs "
                  f"{r['params_ref_M']:.1f} M parameters); load average {os.getloadavg()[0]:.2f}")
            if args.profile:
                print(r["profile"])
        if args.skip_acting:
            continue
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
