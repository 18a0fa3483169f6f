"""benchmarks/bench_skills.py --vs-reference runs at a tiny size and both steps train the same-sized networks."""
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]


def _tiny_reference(full: bool = False):
    """The bench's RefDEPSStep and our model at the tiny size, and the reference's loss on a tiny batch."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_skills as bs
    finally:
        sys.path.pop(0)
    cfg = bs.ref_config("tiny")
    model = bs.make_skill_model(cfg)
    ref = bs.RefDEPSStep(cfg, model.encoder.feature_dim, full=full)
    td = bs.tiny_skill_batch(2, 6, config=cfg)
    loss = ref(torch.randn(2, 6, model.encoder.feature_dim), td[bs.keys.STATE], td[bs.keys.ACTION], td[bs.keys.MASK])
    return model, ref, loss


def test_reference_step_has_our_layer_sizes_and_trains():
    model, ref, loss = _tiny_reference()
    ours = sum(p.numel() for n, p in model.named_parameters() if "embed" not in n)  # the ref reads the language
    assert sum(p.numel() for p in ref.parameters()) == ours
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in ref.parameters())


def test_vs_reference_prints_a_ratio():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_skills.py"), "--sizes", "tiny", "--vs-reference",
         "--skip-acting", "--skip-training", "--ref-batch", "2x6", "--train-repeats", "1", "--threads", "1"],
        capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "[tiny] training step vs reference (features in, batch 2x6" in out.stdout and "ratio" in out.stdout


def test_reference_whole_step_trains():
    _, ref, loss = _tiny_reference(full=True)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in ref.network_parameters())
    assert sum(p.numel() for p in ref.network_parameters()) < sum(p.numel() for p in ref.parameters())
