"""torchrl-skills eval: any checkpoint of ours, evaluated closed loop on registry tasks (robosuite, smoke scale)."""
from __future__ import annotations

import csv
import json

import pytest

from torchrl_skills.data import DemoDataset
from torchrl_skills.evaluation.stats import wilson_interval
from torchrl_skills.recipes import cli
from torchrl_skills.recipes import evaluate as E
from torchrl_skills.recipes import train_bc as B
from torchrl_skills.testing import smoke_skill_runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A pretrain-skills run (1 epoch), a finetune-skills run on Lift (2 epochs, evaluated after epoch 2) and a
    train-bc pretraining run (1 epoch), all smoke-sized, on synthetic demos."""
    root = tmp_path_factory.mktemp("eval")
    skills = smoke_skill_runs(root)
    finetune, fc = skills["finetune"], skills["finetune_cfg"]
    bc = B.smoke()
    bc.data.root, bc.log.run_dir, bc.optim.epochs = str(root / "demos"), str(root / "bc"), 1
    B.main(bc)
    return {"root": root, "finetune": finetune, "finetune_cfg": fc}


def _cfg(runs, **kw) -> E.EvaluateConfig:
    cfg = E.smoke()
    cfg.checkpoint, cfg.run_dir = str(runs["root"] / "ft"), str(runs["root"] / "eval")
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_eval_of_a_finetuned_checkpoint_equals_the_finetune_jobs_own_evaluation(runs):
    """Same checkpoint, same env settings and eval seed (1000, hashed): the same successes and the same skills chosen
    step by step (the segment statistics of the rollouts), on 1 worker and on 2."""
    ft, fc = runs["finetune"], runs["finetune_cfg"]
    assert fc.eval.seed == E.PROTOCOLS["none"]["seed"] and fc.eval.num_rollouts == 2 and fc.eval.max_steps == 10
    out = E.main(_cfg(runs))
    task = out["tasks"]["robosuite/Lift"]
    assert out["kind"] == "skills" and out["epoch"] == 2 and out["checkpoint"].endswith("ckpt_0002.pt")
    assert (out["num_rollouts"], out["max_steps"], out["seed"], out["seeding"]) == (2, 10, 1000, "hashed")
    assert task["success"] == ft["success_by_epoch"][2] == ft["final_success"]
    assert task["rollout_segments"] == ft["rollout_segments"]
    assert task["rollout_length"] == [10, 10] and task["mean_length"] == 10  # Lift is not solved in 10 steps at smoke scale
    # Lift's id in the task table of the finetune run's data.root, as the finetuning used it
    assert task["task_id"] == DemoDataset.open(runs["root"] / "demos").task_id("Lift")
    lo, hi = wilson_interval(task["successes"], 2)
    assert (task["ci_low"], task["ci_high"]) == (lo, hi) and task["ci_low"] <= task["success"] <= task["ci_high"]
    # eval.csv: one row per task with its count and interval; eval.json: the summary
    rows = list(csv.DictReader(open(out["eval_csv"])))
    assert [r["task"] for r in rows] == ["robosuite/Lift"] and list(rows[0]) == list(E.CSV_COLUMNS)
    assert (rows[0]["num_rollouts"], rows[0]["successes"], rows[0]["kind"]) == ("2", str(task["successes"]), "skills")
    assert float(rows[0]["ci_high"]) == pytest.approx(task["ci_high"]) and json.loads(rows[0]["faults"]) == {}
    assert json.loads(open(out["eval_json"]).read())["tasks"]["robosuite/Lift"]["rollout_seeds"] == task["rollout_seeds"]
    assert not list((runs["root"] / "eval").glob("*.tmp"))

    two = E.main(_cfg(runs, workers=2, run_dir=str(runs["root"] / "eval2")))
    t2 = two["tasks"]["robosuite/Lift"]
    assert task["ran_on"] == {"backend": "serial", "processes": 1} and t2["ran_on"]["backend"] == "process"
    for key in ("success", "rollout_success", "rollout_length", "rollout_seeds", "rollout_segments", "ci_low", "ci_high"):
        assert t2[key] == task[key], key


def test_eval_of_a_bc_checkpoint_and_the_cli(runs, capsys, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    run_dir = runs["root"] / "eval-bc"
    rc = cli.main(["eval", "--preset", "smoke", f"checkpoint={runs['root'] / 'bc'}", "kind=bc", "num_rollouts=1",
                   "max_steps=3", f"log.run_dir={run_dir}", "tasks=[robosuite/Lift]"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-2000:]
    out = json.loads(captured.out)
    assert out["kind"] == "bc" and out["tasks"]["robosuite/Lift"]["rollout_length"] == [3]
    assert out["tasks"]["robosuite/Lift"]["ci_low"] == 0.0 or out["tasks"]["robosuite/Lift"]["successes"] == 1
    assert (run_dir / "eval.csv").is_file() and (run_dir / "config.json").is_file()


def test_eval_bad_inputs_are_one_clear_error(runs, capsys):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        E.main(_cfg(runs, checkpoint=str(runs["root"] / "nothing")))
    with pytest.raises(ValueError, match="unknown task 'robosuite/Nope'"):
        E.main(_cfg(runs, tasks=["robosuite/Lift", "robosuite/Nope"], run_dir=str(runs["root"] / "bad")))
    assert not (runs["root"] / "bad").exists()  # refused before any work
    with pytest.raises(ValueError, match=r"holds a 'skills' model .* not kind='bc'"):
        E.main(_cfg(runs, kind="bc"))
    with pytest.raises(ValueError, match="not in the task table"):
        E.main(_cfg(runs, tasks=["robosuite/Door"]))
    with pytest.raises(ValueError, match="protocol must be one of"):
        E.EvaluateConfig(protocol="table1")
    with pytest.raises(ValueError, match="kind must be"):
        E.EvaluateConfig(kind="ppo")
    rc = cli.main(["eval", "--preset", "smoke", f"checkpoint={runs['root'] / 'nothing'}",
                   f"run_dir={runs['root'] / 'bad-cli'}"])
    err = capsys.readouterr().err
    assert rc == 2 and "no checkpoint at" in err and "Traceback" not in err


def test_protocol_libero_fills_in_paper_a_values_and_keeps_overrides():
    cfg = E.EvaluateConfig(protocol="libero", tasks=["robosuite/Lift"])
    assert E.resolved(cfg) == {"num_rollouts": 20, "max_steps": 600, "image_size": 128, "seed": 0, "seeding": "offset"}
    cfg = E.EvaluateConfig(protocol="libero", tasks=["robosuite/Lift"], max_steps=5, num_rollouts=2)
    assert E.resolved(cfg) == {"num_rollouts": 2, "max_steps": 5, "image_size": 128, "seed": 0, "seeding": "offset"}
    none = E.EvaluateConfig(tasks=["robosuite/Lift"], seed=0)
    assert E.resolved(none)["seed"] == 0 and E.resolved(none)["seeding"] == "hashed"  # an explicit 0 stays 0
    table1 = cli.make_config("eval", "libero90")
    from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT

    assert table1.tasks == [f"libero/libero_90/{t}" for t in PAPER_A_LIBERO_HELDOUT] and table1.protocol == "libero"
    assert E.resolved(table1)["num_rollouts"] == 20 and E.resolved(table1)["max_steps"] == 600
