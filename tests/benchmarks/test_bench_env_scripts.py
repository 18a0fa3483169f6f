"""benchmarks/bench_metaworld_env.py and bench_robosuite_env.py run at a tiny size and print their overhead figures
(the figures themselves are measurements, not checked here)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(script, *args):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True, text=True,
                         timeout=600, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


@pytest.mark.parametrize("clock", ["cpu", "wall"])
def test_metaworld_bench_prints_overheads(clock):
    stdout = _run("bench_metaworld_env.py", "--state-only", "--steps", "3", "--rounds", "5", "--clock", clock, "--floors")
    assert f"5 bracketed rounds x 3 steps ({clock} clock), same final state as raw: True" in stdout
    for loop in ("raw + torch op", "inner _step", "evaluation loop", "rollout", "step+step_mdp", "step_and_maybe_reset"):
        assert any(line.startswith(f"[state only] {loop} ") and "overhead" in line for line in stdout.splitlines()), loop
    for name in ("raw", "inner _step", "evaluation loop"):
        assert f"[where the time goes] {name} " in stdout
    assert "[physics stubbed] us per step:" in stdout
    for name in ("action via .numpy()", "+ obs as numpy", "+ output tensors", "+ TensorDicts (= _step)"):
        assert f"[floors] {name} " in stdout


def test_metaworld_bench_refuses_fewer_than_5_rounds():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_metaworld_env.py"), "--rounds", "4"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "--rounds must be >= 5" in out.stderr


def test_robosuite_bench_prints_overheads(tmp_path):
    path = tmp_path / "out.json"
    _run("bench_robosuite_env.py", "--state-only", "--steps", "3", "--rounds", "5", "--json", str(path))
    res = json.loads(path.read_text())["state_only"]
    assert res["same_final_state_as_raw"] is True and res["rounds"] == 5
    for loop in ("evaluation loop", "rollout", "step+step_mdp", "step_and_maybe_reset"):
        assert isinstance(res[loop]["overhead_pct"], float)
        q1, q3 = res[loop]["overhead_pct_25_75"]
        lo, hi = res[loop]["overhead_pct_median_ci95"]
        assert q1 <= res[loop]["overhead_pct"] <= q3 and lo <= res[loop]["overhead_pct"] <= hi


def _rounds_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_rounds", ROOT / "benchmarks" / "_rounds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bracketed_rounds_compare_each_side_with_the_raw_runs_around_it():
    """A side's overhead in a round is its step time over the mean of the raw step times just before and after it
    (computed here by hand from the rates the fakes return), and every side gets its own pair of raw runs."""
    rounds = _rounds_module()
    calls = []
    raw_rates = iter([100.0, 80.0, 50.0, 100.0, 100.0, 100.0])
    side_rates = {"a": iter([40.0, 90.0]), "b": iter([25.0, 50.0])}

    def raw():
        calls.append("raw")
        return next(raw_rates)

    def side(name):
        return lambda: calls.append(name) or next(side_rates[name])

    out = rounds.bracketed_rounds(raw, {"a": side("a"), "b": side("b")}, 2)
    assert calls == ["raw", "a", "raw", "b", "raw"] * 2
    assert out["raw"] == [100.0, 80.0, 50.0, 100.0, 100.0, 100.0]
    expect_a = [100 * ((1 / 40) / ((1 / 100 + 1 / 80) / 2) - 1), 100 * ((1 / 90) / ((1 / 100 + 1 / 100) / 2) - 1)]
    expect_b = [100 * ((1 / 25) / ((1 / 80 + 1 / 50) / 2) - 1), 100 * ((1 / 50) / ((1 / 100 + 1 / 100) / 2) - 1)]
    assert out["a"]["overheads_pct"] == pytest.approx(expect_a)
    assert out["b"]["overheads_pct"] == pytest.approx(expect_b)
    assert out["a"]["rates"] == [40.0, 90.0]
    assert rounds.spread([5.0, 1.0, 3.0, 2.0, 4.0]) == (3.0, 2.0, 4.0)
    assert rounds.spread([7.0]) == (7.0, 7.0, 7.0)


def test_median_ci_matches_the_order_statistics_of_a_binomial_table():
    """The 95 % interval of a median from n rounds is (x_(j), x_(n+1-j)) for the largest j with
    P(Binomial(n, 1/2) <= j - 1) <= 0.025. By hand: n=10: P(<=1) = 11/1024 = 0.011, P(<=2) = 56/1024 = 0.055 -> j=2;
    n=20: P(<=5) = 0.021, P(<=6) = 0.058 -> j=6; n=40: P(<=13) = 0.019, P(<=14) = 0.040 -> j=14. Below 6 rounds no
    pair of ranks reaches 95 % (P(<=0) = 1/32 > 0.025 at n=5)."""
    rounds = _rounds_module()
    for n, j in ((10, 2), (20, 6), (40, 14)):
        values = [float(v) for v in range(n, 0, -1)]  # unsorted input
        assert rounds.median_ci(values) == (float(j), float(n + 1 - j))
    assert rounds.median_ci([3.0, 1.0, 2.0, 5.0, 4.0]) == (1.0, 5.0)
