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
    assert f"5 rounds x 3 steps ({clock} clock), same final state as raw: True" in stdout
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
