"""Benchmark of the paper-A skill model: acting latency and training throughput. Prints figures.

1. Acting latency per step at history length t (default 600, LIBERO's horizon): our actor carries the π^K, π^Z
   and π^A recurrent states in the tensordict (O(1) per step) vs re-running the three networks over the whole
   history at every step, as the reference code (DEPS) acts. Both use the same per-step features (the image
   encoder costs the same in both and is timed separately), so the ratio isolates the recurrent part.
2. Training throughput of ParameterizedSkillLoss (forward + backward + Adam step) in episode-steps/s.
3. Training step against the reference code's networks at matched sizes (``--vs-reference``): our loss and a plain
   re-implementation of DEPS's step (:class:`RefDEPSStep`, written from guptbot/DEPS: packed bidirectional GRU q,
   causal GRU π^K / π^Z over the padded batch with the language joining after the GRU, the Markov compressed π^A
   run once per skill in a Python loop with torch.distributions, NLL weighted by q(k), ``kl_div(log_target=True)``
   on ``log(p + 1e-20)``, the MSE z term and the argmax norm penalty) on the same per-step features. Both start
   from the feature (the camera features are a 64-d-per-camera input, the ResNet trunks cost the same on both sides
   and are left out), at batch ``--ref-batch`` (default 8 × 150, one row 2 steps shorter). ``--ref-full`` also times
   DEPS's whole step (its residual correction network, logged passes, weight-0 discriminator), which computes more
   than our loss does. The steps are timed interleaved in one process, ``--train-repeats`` rounds; the ratio is the
   reference's best time over ours. ``--compile`` runs our loss's forward through ``torch.compile``.

Every figure is the best of ``--repeats`` timed calls, so that other jobs on a shared machine inflate it less.

Sizes: "cpu" (small conv camera, widths 128, π^A's compression MLP included) and "paper" (ResNet-18 trunk on two 128×128 cameras, widths 1024,
Appendix C.1). On a CPU the paper size is run at a tiny batch; it is meant for a GPU.

Usage:
    python benchmarks/bench_skills.py [--sizes cpu,paper] [--t 600] [--repeats 20] [--threads 2]
        [--acting-threads 1] [--skip-training] [--vs-reference] [--ref-batch 8x150] [--ref-full] [--compile]
        [--profile]
"""
from __future__ import annotations

import argparse
import os
import time

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.skills import SkillModelConfig, make_skill_model
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss
from torchrl_skills.testing.nets import tiny_skill_batch

# DEPS's architecture (the reference step has its Markov compressed subpolicy and a 2-d z), not the library's
# default (an LSTM π^A, Z = 4): the timings compare like with like
_DEPS = dict(subpolicy="markov", param_dim=2)
SIZES = {
    "cpu": dict(**_DEPS,
        image_keys=(keys.IMAGE,), camera="conv", camera_dim=64, num_tasks=10, q_hidden=128, q_layers=2,
        q_head_hidden=(128,), prior_hidden=128, prior_layers=2, prior_head_hidden=(128,), lstm_hidden=128,
        subpolicy_mlp=(128,), compression_hidden=(128, 128), n_components=5,
    ),
    "paper": dict(**_DEPS, num_tasks=90),
    "tiny": dict(**_DEPS,  # for the script's test only
        image_keys=(keys.IMAGE,), camera="conv", camera_dim=8, num_tasks=3, q_hidden=8, q_layers=1,
        q_head_hidden=(8,), prior_hidden=8, prior_layers=1, prior_head_hidden=(8,), compression_hidden=(8,),
        subpolicy_mlp=(8,), markov_w_hidden=8, task_embed_dim=4,
    ),
}
IMAGE_SIZE = {"cpu": 64, "paper": 128, "tiny": 16}
TRAIN_BATCH = {"cpu": (3, 100), "paper": (1, 32), "tiny": (2, 6)}


def _adam_step(loss, td, lr: float = 3e-4, compile: bool = False):
    """One training step of ``loss`` on ``td`` (forward, backward of the summed ``loss_*`` terms, Adam), as a closure.

    ``compile`` runs the loss's forward through ``torch.compile``, as the trainer's ``optim.compile`` does.
    """
    from torchrl_skills.training import sum_losses

    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    forward = torch.compile(loss) if compile else loss

    def step():
        total = sum_losses(forward(td))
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


def _mask_rows(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """DEPS's ``utils.mask_tensor``: a zero tensor with each row's valid prefix copied in, one row at a time."""
    out = torch.zeros(x.shape, dtype=x.dtype)
    for i in range(x.shape[0]):
        out[i, : lengths[i]] = x[i, : lengths[i]]
    return out


class _RefGMM(nn.Module):
    """DEPS's ``GMMHead`` at our head's sizes: an MLP, tanh means, softplus std + 1e-4, a torch.distributions
    ``MixtureSameFamily`` of ``Independent(Normal)`` and a 2-way gripper ``Categorical`` (``GMMWithBinary``)."""

    def __init__(self, in_dim: int, hidden, M: int, arm: int) -> None:
        super().__init__()
        self.M, self.arm = M, arm
        self.net = _mlp(in_dim, M * (1 + 2 * arm) + 2, hidden)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        B, T = x.shape[:2]
        M, A = self.M, self.arm
        out = self.net(x.reshape(B * T, -1)).view(B, T, -1)  # robomimic's time_distributed
        logits, loc = out[..., :M], torch.tanh(out[..., M:M + M * A].unflatten(-1, (M, A)))
        scale = F.softplus(out[..., M + M * A:M + 2 * M * A].unflatten(-1, (M, A))) + 1e-4
        D = torch.distributions
        gmm = D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(loc, scale), 1))
        binary = (action[..., -1] + 1) / 2
        binary = torch.where(binary == 0.5, torch.ones_like(binary), binary)  # DEPS: zero padding counts as 1
        return gmm.log_prob(action[..., :-1]) + D.Categorical(logits=out[..., M + 2 * M * A:]).log_prob(binary)


class RefDEPSStep(nn.Module):
    """A plain re-implementation of the reference code's (guptbot/DEPS) training step, for timing only.

    Written from DEPS's ``networks/networks.py`` (``VariationalNetwork``, ``DiscretePolicyNetwork``,
    ``ContinuousPolicyNetwork``, ``StochasticLowLevelPolicyNetworkWithCompression``), ``networks/gmm_head.py``,
    ``deps.py`` (``Deps.get_actions``, ``calculate_weighted_loss``, ``update_policies``) and ``utils/utils.py``
    (``mask_tensor``), laid out as DEPS computes it:

    * q: ``pack_padded_sequence(enforce_sorted=False)`` → bidirectional GRU → ``pad_packed_sequence``, softmax
      probabilities, per-step z masked (``mask_tensor``) and averaged over the valid steps;
    * π^K, π^Z: causal GRUs over the padded batch (no packing), the language joining after the GRU;
    * π^A: evaluated once per skill in a Python loop over K (z of skill k repeated over T), each call building
      its ``MixtureSameFamily`` + gripper ``Categorical`` and masking its −log p row by row;
    * the loss: Σ_k q(k)·NLL_k, ``kl_div(log(p + 1e-20), log(q + 1e-20), log_target=True)``, the z MSE weighted by
      sg[q] and divided by Z, the centre (norm) loss on q's mean z of the argmax skill (a loop over the batch),
      weights 0.1 / 0.01 / 0.1; the NLL reads q's mean z + N(0, 1)/100.

    Inputs: the per-step feature ``[B, T, F]`` (cameras + proprio + language, the language last), the proprio
    ``[B, T, S]``, the action ``[B, T, 7]`` and the mask. Sizes follow a :class:`SkillModelConfig` so that both sides
    have the same layers and widths (DEPS's own widths differ: its heads have one hidden layer over ``[h; a
    H-wide language projection]``, and its GMM trunk one more 1024 layer; equal parameter counts are checked by
    tests/benchmarks/test_bench_skills_script.py).

    ``full=True`` adds what DEPS's step computes beyond those networks (not in our default loss): the residual
    "correction" network (two ``compression_hidden[-1]``-wide layers over ``[feature; z; sg[compressed]]``) with
    its second GMM pass and its NLL weighted by sg[q]; π^A's K passes with π^Z's z (forward only, DEPS logs their
    NLL); the logged per-skill GMM variance and sampled-action MSE, q's entropy, the switch counts; and the
    weight-0 task discriminator (520 × 2, its own Adam step).
    """

    def __init__(self, cfg: SkillModelConfig, feature_dim: int, full: bool = False) -> None:
        super().__init__()
        K, Z, H, L, A = cfg.num_skills, cfg.param_dim, cfg.q_hidden, cfg.q_layers, cfg.action_dim
        self.K, self.Z, self.S, self.lang, self.arm = K, Z, cfg.subpolicy_state_dim, cfg.task_dim, cfg.arm_dim
        self.full = full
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
        self.gmm = _RefGMM(comp[-1], cfg.subpolicy_mlp, cfg.n_components, self.arm)
        if full:
            self.correction = _mlp(feature_dim + comp[-1] + Z, comp[-1], (comp[-1],), act=nn.Tanh)
            self.discriminator = _mlp(Z, 90, (520, 520))
            self.disc_opt = torch.optim.Adam(self.discriminator.parameters(), lr=3e-4)

    def network_parameters(self):
        """The parameters of the networks both sides have (the full step's extras left out)."""
        extra = {id(p) for m in ("correction", "discriminator") if hasattr(self, m) for p in getattr(self, m).parameters()}
        return [p for p in self.parameters() if id(p) not in extra]

    def _pi_a(self, feat, state, z_k):
        """DEPS's compressed π^A for one skill: ``c = tanh(W(z)·[s; 1])``, the tanh MLP over [c; z]."""
        B, T, _ = state.shape
        w = self.w(z_k).view(B, T, -1, self.S + 1)
        s1 = torch.cat([state, torch.ones(B, T, 1)], -1).unsqueeze(-2)
        c = torch.tanh((w * s1).sum(-1))
        emb = self.compression(torch.cat([c, z_k], -1))
        corrected = None
        if self.full:
            corrected = emb.detach() + self.correction(torch.cat([feat, z_k.detach(), emb.detach()], -1))
        return emb, corrected

    def forward(self, feat, state, action, mask):
        B, T, _ = feat.shape
        K, Z = self.K, self.Z
        lengths = mask.sum(-1)
        n = lengths.sum()
        packed = pack_padded_sequence(torch.cat([feat, action], -1), lengths, batch_first=True, enforce_sorted=False)
        out, _ = self.q_gru(packed)
        h, _ = pad_packed_sequence(out, batch_first=True, total_length=T)
        q = F.softmax(self.q_logits(h), -1)  # [B, T, K]
        z_q = _mask_rows(self.q_z(h), lengths).sum(1) / lengths.view(-1, 1)
        z_q = z_q.reshape(B, K, Z)
        z_noisy = z_q + torch.randn_like(z_q) / 100
        nll_k, nll_corr_k = [], []
        for k in range(K):  # Deps.get_actions: one π^A pass per skill
            emb, corrected = self._pi_a(feat, state, z_noisy[:, k].reshape(B, 1, Z).repeat(1, T, 1))
            nll_k.append(-_mask_rows(self.gmm.log_prob(emb, action), lengths))
            if self.full:
                nll_corr_k.append(-_mask_rows(self.gmm.log_prob(corrected, action), lengths))
        lang = feat[..., -self.lang:]
        hk, _ = self.k_gru(feat[..., :-self.lang])
        p = F.softmax(self.k_head(torch.cat([hk, lang], -1)), -1)
        hz, _ = self.z_gru(feat[..., :-self.lang])
        p_z = self.z_head(torch.cat([hz, lang], -1)).view(B, T, K, 2 * Z)[..., :Z]
        nll = (torch.stack(nll_k, -1) * q).sum() / n
        greedy = q.argmax(-1)
        centre = torch.zeros(B, T, Z)
        for b in range(B):  # Deps.update_policies: the argmax skill's z, episode by episode
            centre[b, : lengths[b]] = z_q[b][greedy[b, : lengths[b]]]
        centre = (centre**2).sum() / n
        kl = F.kl_div(torch.log(p + 1e-20), torch.log(q + 1e-20), reduction="none", log_target=True)
        kl = _mask_rows(kl, lengths).sum() / n
        target = z_q.reshape(B, 1, K, Z).repeat(1, T, 1, 1)
        mse = _mask_rows(F.mse_loss(p_z, target, reduction="none").sum(-1) * q.detach(), lengths).sum() / (n * Z)
        total = nll + 0.1 * centre + 0.1 * kl + 0.01 * mse
        if self.full:
            total = total + (torch.stack(nll_corr_k, -1) * q.detach()).sum() / n
            total = total + 0.0 * self._full_extras(feat, state, action, lengths, q, p, z_q, p_z)
        return total

    def _full_extras(self, feat, state, action, lengths, q, p, z_q, p_z):
        """The rest of DEPS's step: logged passes and statistics, and the weight-0 discriminator's loss."""
        B, T, _ = feat.shape
        for k in range(self.K):  # output_actions_latent: π^A with π^Z's z, logged only
            emb, _ = self._pi_a(feat, state, p_z[:, :, k])
            _mask_rows(self.gmm.log_prob(emb, action), lengths)
        with torch.no_grad():
            for k in range(self.K):  # get_masked_variance / get_masked_mse_loss (a sample per skill)
                emb, _ = self._pi_a(feat, state, z_q[:, k].reshape(B, 1, self.Z).repeat(1, T, 1))
                _mask_rows(self.gmm.net(emb)[..., :self.gmm.M], lengths)
                sampled = torch.randn(B, T, action.shape[-1])
                tgt = action.clone()
                for b in range(B):
                    tgt[b, : lengths[b]] = sampled[b, : lengths[b]]
                F.mse_loss(tgt, action, reduction="none").sum(-1)
            greedy, greedy_p = q.argmax(-1), p.argmax(-1)
            for b in range(B):
                L = lengths[b].item()
                (greedy[b, 1:L] != greedy[b, : L - 1]).sum().item(), torch.unique(greedy[b, :L]).numel()
                (greedy_p[b, :L] == greedy[b, :L]).sum().item()
            _mask_rows(torch.distributions.Categorical(q).entropy(), lengths).sum().item()
        sampled_k = torch.distributions.Categorical(probs=q).sample()
        inp = torch.cat([z_q[b][sampled_k[b, : lengths[b]]] for b in range(B)], 0)
        target = torch.randint(0, 90, (inp.shape[0],))
        self.disc_opt.zero_grad()
        F.cross_entropy(self.discriminator(inp.detach()), target).backward()
        self.disc_opt.step()
        self.disc_opt.zero_grad()
        return -F.cross_entropy(self.discriminator(inp), target)


def ref_config(size: str) -> SkillModelConfig:
    """The features-only config of ``size``: the cameras' 64-d features stand in as an object-state input."""
    base = dict(SIZES[size])
    n_cams = len(base.pop("image_keys", (keys.IMAGE, keys.WRIST_IMAGE)))
    base.pop("camera", None)
    cam_dim = base.pop("camera_dim", 64)
    return SkillModelConfig(**base, image_keys=(), object_state_dim=n_cams * cam_dim)


def bench_vs_reference(size: str, batch: tuple[int, int], repeats: int, profile: bool = False, full: bool = False,
                       compile: bool = False) -> dict:
    """Our step, DEPS's step at our networks' sizes and (``full``) DEPS's whole step, timed interleaved."""
    torch.manual_seed(0)
    cfg = ref_config(size)
    if not cfg.num_tasks:
        cfg.num_tasks = 10
    model = make_skill_model(cfg)
    B, T = batch
    td = tiny_skill_batch(B, T, config=cfg)
    loss = ParameterizedSkillLoss.from_model(model)
    fdim = model.encoder.feature_dim
    feat = torch.randn(B, T, fdim)
    state, action, mask = td[keys.STATE], td[keys.ACTION], td[keys.MASK]

    def ref_step(full_step: bool):
        ref = RefDEPSStep(cfg, fdim, full=full_step)
        opt = torch.optim.Adam(ref.network_parameters(), lr=3e-4)

        def reference():
            total = ref(feat, state, action, mask)
            opt.zero_grad()
            total.backward()
            opt.step()

        return ref, reference

    res = {}
    ours = _adam_step(loss, td, compile=compile)
    t0 = time.perf_counter()
    ours()  # with --compile, this first call compiles
    res["first_call_s"] = time.perf_counter() - t0
    ref, reference = ref_step(False)
    fns = {"ours": ours, "reference": reference}
    if full:
        ref_full, fns["reference_full"] = ref_step(True)
        res["params_ref_full_M"] = sum(p.numel() for p in ref_full.parameters()) / 1e6
    for name, fn in fns.items():
        if name != "ours":
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):  # interleaved, so that load swings hit both
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    res.update({k: min(v) for k, v in times.items()})
    res["spread"] = {k: (min(v), max(v)) for k, v in times.items()}
    res["ratio"] = res["reference"] / res["ours"]
    if full:
        res["ratio_full"] = res["reference_full"] / res["ours"]
    res["params_ours_M"] = sum(p.numel() for p in model.parameters()) / 1e6
    res["params_ref_M"] = sum(p.numel() for p in ref.parameters()) / 1e6
    if profile:
        from torch.profiler import ProfilerActivity, profile as tprofile, record_function

        res["profile"] = {}
        for name in ("ours", "reference"):
            with tprofile(activities=[ProfilerActivity.CPU]) as prof:
                with record_function(f"{name}_step"):
                    fns[name]()
            res["profile"][name] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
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
    p.add_argument("--profile", action="store_true",
                   help="print torch.profiler's top ops of our and the reference's --vs-reference steps")
    p.add_argument("--ref-full", action="store_true",
                   help="also time the reference's whole step (its correction network, logged passes, discriminator)")
    p.add_argument("--compile", action="store_true", help="run our loss's forward through torch.compile")
    args = p.parse_args()
    print(f"torch {torch.__version__}, acting threads {args.acting_threads}, training threads {args.threads}, cpu, "
          f"load average {os.getloadavg()[0]:.2f}")
    for size in args.sizes.split(","):
        if args.vs_reference:
            torch.set_num_threads(args.threads)
            B, T = (int(v) for v in args.ref_batch.lower().split("x"))
            r = bench_vs_reference(size, (B, T), args.train_repeats, args.profile, args.ref_full, args.compile)
            tag = ", ours compiled" if args.compile else ""
            print(f"[{size}] training step vs reference (features in, batch {B}x{T}, best of {args.train_repeats} "
                  f"interleaved, {args.threads} thread(s){tag}): ours {r['ours']:.3f} s, reference "
                  f"{r['reference']:.3f} s, ratio {r['ratio']:.2f}x ({r['params_ours_M']:.2f} M vs "
                  f"{r['params_ref_M']:.2f} M parameters); load average {os.getloadavg()[0]:.2f}")
            print(f"[{size}]   spread (min-max s): " + ", ".join(
                f"{k} {lo:.3f}-{hi:.3f}" for k, (lo, hi) in r["spread"].items())
                  + f"; our first call {r['first_call_s']:.1f} s")
            if args.ref_full:
                print(f"[{size}] training step vs the reference's whole step (+ correction network, logged passes, "
                      f"discriminator; {r['params_ref_full_M']:.2f} M parameters): reference {r['reference_full']:.3f} s, "
                      f"ratio {r['ratio_full']:.2f}x")
            if args.profile:
                for name, table in r["profile"].items():
                    print(f"[{size}] profile of the {name} step")
                    print(table)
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
