import math

import pytest

from torchrl_skills.testing import write_multitask_demos as write_demos
from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.recipes import skills_pipeline as S
from torchrl_skills.recipes.cli import make_config


def _check_outputs(out, run, methods, seeds):
    table = ResultsTable.from_csv(run / "results.csv")
    assert table.methods() == methods
    assert sorted({r.seed for r in table.records}) == seeds
    for m in methods:
        s = out["summary"][m]
        assert s["num_tasks"] == 1 and s["rollouts"] == s["evaluations"]  # smoke: 1 rollout per evaluation
        assert math.isnan(s["t_cv"])  # a single held-out task: no T-CV
        lo, hi = s["ci"]["mean_success"]
        assert lo <= s["mean_success"] <= hi
    for name in ("results.csv", "results.md", "success_curve.png", "segmentation.png"):
        assert (run / name).stat().st_size > 0
    text = (run / "results.md").read_text()
    assert "Mean [95% CI]" in text and "\nskills " in text


def test_pipeline_on_existing_demos(tmp_path):
    """An existing dataset (demos=...) replaces the collection; everything else runs for real."""
    cfg = S.smoke()
    cfg.run_dir = str(tmp_path / "pipe")
    cfg.demos = str(tmp_path / "demos")
    cfg.seeds = [95, 96]
    write_demos(tmp_path / "demos", per_task=1, tasks=("robosuite/Stack", "robosuite/Lift"))
    out = S.main(cfg)
    assert out["demos"]["collected"] is False
    _check_outputs(out, tmp_path / "pipe", ["skills", "bc", "bc_untrained", "prise"], [95, 96])
    assert sum(out["pretrain_segments"]["usage"]) == pytest.approx(1.0)
    assert set(out["pretrain_segments"]["mechanism"]) >= {"posterior_entropy", "delta_zero_z", "delta_swap_skill"}
    # the acting diagnostics (issue 24): both pretrained models rolled out on a pretraining task from the same
    # initial states, the teacher-forced scores of both, π^A's use of the state; in results.md beside Table 1
    acting = out["acting"]
    for name in ("skills", "bc"):
        (task, cell), = acting["closed_loop"][name]["tasks"].items()
        assert task == "robosuite/Stack" and cell["rollouts"] == 1 and cell["max_steps"] == 5
        assert cell["ci"][0] <= cell["success"] <= cell["ci"][1]
    assert {"q_arm_mse", "prior_gripper_agreement", "c_saturated"} <= set(acting["teacher_forced"]["skills"])
    assert "arm_mse" in acting["teacher_forced"]["bc"] and set(acting["state_use"]) == {
        "c not saturated", "action varies within skills"}
    assert "## Acting in distribution" in (tmp_path / "pipe" / "results.md").read_text()
    assert (tmp_path / "pipe" / "acting" / "seed95.json").is_file()
    # the paired test skills vs BC over the 2 (task, seed) cells
    (name, p), = out["paired"].items()
    assert name == "skills vs bc" and p["n_pairs"] == 2 and 0.0 <= p["p_permutation"] <= 1.0
    # only one pretraining run per method (pretrain_per_seed=False)
    assert [p.name for p in (tmp_path / "pipe" / "pretrain-skills").iterdir()] == ["seed95"]
    # a rerun reuses every finished cell (same table), and its compute tally only grows (issue 15: ~0 s before)
    import json

    first = json.loads((tmp_path / "pipe" / "timings.json").read_text())
    assert first["invocations"] == 1 and first["finetune_eval_s"] > 0 and first["pretrain_s"] > 0
    again = S.main(cfg)
    assert again["table"] == out["table"]
    second = json.loads((tmp_path / "pipe" / "timings.json").read_text())
    assert second["invocations"] == 2 and second["pretrain_s"] >= first["pretrain_s"]
    assert f"summed over 2 invocation(s)" in (tmp_path / "pipe" / "results.md").read_text()
    # report_only: the table of the finished cells, the unfinished ones listed, nothing trained
    (tmp_path / "pipe" / "finetune" / "bc" / "Lift" / "pt1" / "seed96" / "results.csv").unlink()
    cfg.report_only = True
    part = S.main(cfg)
    assert part["missing_cells"] == ["bc/Lift/seed96"]
    assert not (tmp_path / "pipe" / "finetune" / "bc" / "Lift" / "pt1" / "seed96" / "results.csv").exists()
    assert part["summary"]["bc"]["evaluations"] == 1 and "Partial" in (tmp_path / "pipe" / "results.md").read_text()


def test_pretraining_sizes_are_separate_methods(tmp_path):
    cfg = S.smoke()
    cfg.run_dir = str(tmp_path / "pipe")
    cfg.demos = str(tmp_path / "demos")
    cfg.pretrain.epochs, cfg.pretrain.checkpoint_every = 2, 1
    cfg.prise_pretrain.epochs, cfg.prise_pretrain.checkpoint_every = 2, 1
    cfg.pretrain_epochs = [1, 2]
    cfg.methods = ["skills", "bc", "prise"]
    write_demos(tmp_path / "demos", per_task=1, tasks=("robosuite/Stack", "robosuite/Lift"))
    out = S.main(cfg)
    table = ResultsTable.from_csv(tmp_path / "pipe" / "results.csv")
    assert table.methods() == ["skills@PT1", "skills@PT2", "bc@PT1", "bc@PT2", "prise@PT1", "prise@PT2"]
    assert sorted({r.pretrain_epochs for r in table.records}) == [1, 2]
    assert set(out["paired"]) == {"skills@PT1 vs bc@PT1", "skills@PT2 vs bc@PT2"}


def test_config_validation():
    with pytest.raises(ValueError, match="also pretraining tasks"):
        S.CollectConfig(train_tasks=["Lift"], heldout_tasks=["Lift"])
    with pytest.raises(ValueError, match="unknown methods"):
        S.SkillsPipelineConfig(methods=["diffusion"])
    with pytest.raises(ValueError, match="not a pretrain checkpoint"):
        S.SkillsPipelineConfig(pretrain_epochs=[3])  # epochs 20, checkpoint_every 5
    cfg = make_config("skills-pipeline", "cpu", ["seeds=[1,2]", "collect.demos_per_task=3", "collect.heldout_demos=2"])
    assert cfg.seeds == [1, 2] and cfg.collect.demos_per_task == 3
    assert cfg.skill_model.object_state_dim == 23 and cfg.collect.object_state_layout == "slots"


def test_presets_follow_the_protocol():
    """The cpu preset: >= 2 held-out tasks and >= 20 rollouts per final evaluation; table1: >= 12 tasks, >= 4
    held out, 3 seeds pretrained separately, 2 pretraining sizes, >= 20 rollouts per evaluation, >= 2 evaluations."""
    cpu, t1 = S.cpu(), S.table1()
    assert len(cpu.collect.heldout_tasks) >= 2 and cpu.eval.num_rollouts >= 20
    assert cpu.eval.every == cpu.finetune.epochs  # the final epoch is evaluated
    assert len(t1.collect.train_tasks) + len(t1.collect.heldout_tasks) >= 12 and len(t1.collect.heldout_tasks) >= 4
    assert len(t1.seeds) == 3 and t1.pretrain_per_seed and len(t1.pretrain_epochs) == 2
    assert t1.eval.num_rollouts >= 20 and t1.finetune.epochs // t1.eval.every >= 2
    assert t1.skill_model.num_tasks == len(t1.collect.train_tasks) + len(t1.collect.heldout_tasks)


@pytest.mark.slow
def test_pipeline_smoke_collects_real_demos(tmp_path):
    cfg = S.smoke()
    cfg.run_dir = str(tmp_path / "pipe")
    out = S.main(cfg)
    assert out["demos"]["collected"] is True
    from torchrl_skills.data import DemoDataset

    ds = DemoDataset.open(tmp_path / "pipe" / "demos")
    assert sorted(t["name"] for t in ds.metadata["tasks"]) == ["robosuite/Lift", "robosuite/Stack"]
    assert ds.num_episodes == 2
    _check_outputs(out, tmp_path / "pipe", ["skills", "bc", "bc_untrained", "prise"], [95])
    assert out["pretrain_segments"]["vs_phases"]["num_episodes"] == 2


# ------------------------------------------------------------------ LIBERO (issue 13): files → import → Table-1 chain
def _libero_files(directory, cfg, demos=3):
    from torchrl_skills.testing import write_libero_hdf5

    directory.mkdir(parents=True, exist_ok=True)
    for i, task in enumerate(cfg.collect.train_tasks + cfg.collect.heldout_tasks):
        name = task.rsplit("/", 1)[-1]
        write_libero_hdf5(directory / f"{name}_demo.hdf5", demos, lengths=[7, 6, 5][:demos], seed=i,
                          language=name.split("_", 2)[2].replace("_", " "))


def test_libero_smoke_pipeline_imports_the_files_and_validates_on_the_held_out_demos(tmp_path):
    """Without LIBERO installed, the libero-smoke chain up to the rollouts (eval.every=0): the LIBERO files are
    imported once, every stage trains on demos 0-1 of its task and logs the loss on demo 2 (val_demos=1)."""
    import torch

    from torchrl_skills.data import DemoDataset

    cfg = make_config("skills-pipeline", "libero-smoke", [f"run_dir={tmp_path / 'pipe'}",
                                                           f"libero_dir={tmp_path / 'libero_90'}", "eval.every=0"])
    cfg.methods = ["skills", "bc", "prise"]
    _libero_files(tmp_path / "libero_90", cfg)
    out = S.main(cfg)
    assert out["demos"]["imported"] is True and out["demos"]["files"] == 2
    ds = DemoDataset.open(tmp_path / "pipe" / "demos")
    held = cfg.collect.heldout_tasks[0].rsplit("/", 1)[-1]
    assert held in {t["name"] for t in ds.metadata["tasks"]} and ds.num_episodes == 6
    run = tmp_path / "pipe"
    for stage in ("pretrain-skills", "pretrain-bc", "pretrain-prise",
                  f"finetune/skills/{held}/pt2", f"finetune/bc/{held}/pt2", f"finetune/prise/{held}/pt2"):
        ckpts = sorted((run / stage.split("/pt")[0] / (f"pt{stage.split('/pt')[1]}" if "/pt" in stage else "")
                        / "seed95" / "checkpoints").glob("ckpt_*.pt"))
        last = torch.load(ckpts[-1], weights_only=False)["history"][-1]
        assert math.isfinite(last["val_loss"]) and "loss" in last, stage
    # the segmentation scores the validation demos: demo 2 of each task, 5 steps long (the training ones: 7 and 6)
    assert out["pretrain_segments"]["mean_episode_length"] == 5
    # a rerun reuses the import
    again = S.main(cfg)
    assert again["demos"]["imported"] is False and again["demos"]["content_hash"] == out["demos"]["content_hash"]


def test_libero_pipeline_errors_name_what_is_missing(tmp_path):
    cfg = make_config("skills-pipeline", "libero-smoke", [f"run_dir={tmp_path / 'pipe'}",
                                                           f"libero_dir={tmp_path / 'nowhere'}"])
    with pytest.raises(FileNotFoundError, match=r"2 of 2 LIBERO files are missing: KITCHEN_SCENE.*_demo\.hdf5"):
        S.main(cfg)
    with pytest.raises(ValueError, match="needs train_demos > 0"):
        make_config("skills-pipeline", "libero-smoke", ["train_demos=0"])
    bad = make_config("skills-pipeline", "libero-smoke", [f"run_dir={tmp_path / 'p2'}", f"libero_dir={tmp_path}",
                                                          "collect.train_tasks=[robosuite/Lift]"])
    with pytest.raises(ValueError, match=r"\['robosuite/Lift'\] are not LIBERO tasks"):
        S.main(bad)


def test_libero90_preset_is_paper_a_protocol():
    """Paper A §4 and Appendix B/C: 80 pretraining + 10 held-out LIBERO-90 tasks, PT 5/10/15/20, seeds 95-97
    pretrained separately, 20 finetuning epochs of batch 2 each evaluated with 20 LIBERO-protocol rollouts."""
    from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT

    cfg = make_config("skills-pipeline", "libero90")
    assert len(cfg.collect.train_tasks) == 80 and [t.rsplit("/", 1)[-1] for t in cfg.collect.heldout_tasks] == list(
        PAPER_A_LIBERO_HELDOUT)
    assert all(t.startswith("libero/libero_90/") for t in cfg.collect.train_tasks + cfg.collect.heldout_tasks)
    assert cfg.pretrain_epochs == [5, 10, 15, 20] and cfg.pretrain.epochs == 20 and cfg.finetune.epochs == 20
    assert cfg.seeds == [95, 96, 97] and cfg.pretrain_per_seed
    assert (cfg.pretrain_batch_size, cfg.finetune_batch_size, cfg.pretrain.lr) == (3, 2, 3e-4)
    assert (cfg.train_demos, cfg.collect.heldout_demos, cfg.val_demos) == (45, 45, 5)
    ev = cfg.eval
    assert (ev.num_rollouts, ev.max_steps, ev.image_size, ev.every, ev.seed, ev.seeding) == (20, 600, 128, 1, 0, "offset")
    assert cfg.skill_model.num_tasks == 90 and cfg.skill_model.camera == "resnet18"
    assert S.resolved(cfg)["import"] == {"libero_dir": "libero_90", "files": 90}


def test_an_all_failure_row_shows_the_pooled_wilson_interval_not_a_point():
    """When every rollout of a row fails, every bootstrap replicate is 0 and its interval [0, 0]; the table shows the
    Wilson 95 % interval of the pooled rollouts instead, [0, z^2 / (n + z^2)] (the Wilson bound at k = 0, by hand),
    marked W and named below the table. A row with mixed outcomes keeps its bootstrap interval."""
    from statistics import NormalDist

    table = ResultsTable()
    for task in ("a", "b"):
        for seed in range(3):
            table.add(method="skills", task=task, seed=seed, epoch=1, success=0.0, num_rollouts=20)
            table.add(method="bc", task=task, seed=seed, epoch=1, success=(seed + 1) / 4, num_rollouts=20)
    summary = S._summaries(table, n_boot=200)
    assert summary["skills"]["ci"]["mean_success"] == [0.0, 0.0]
    z = NormalDist().inv_cdf(0.975)
    assert summary["skills"]["successes"] == 0 and summary["skills"]["rollouts"] == 120
    assert summary["skills"]["ci_pooled_wilson"] == pytest.approx([0.0, z * z / (120 + z * z)])  # 0.031
    assert summary["bc"]["successes"] == 60  # (5 + 10 + 15) * 2
    text = S._format_table(table, summary, {})
    skills_row = next(line for line in text.splitlines() if line.startswith("skills "))
    bc_row = next(line for line in text.splitlines() if line.startswith("bc "))
    assert "0.00 [0.00, 0.03]W" in skills_row
    lo, hi = summary["bc"]["ci"]["mean_success"]
    assert f"[{lo:.2f}, {hi:.2f}]" in bc_row and "W" not in bc_row.split("bc", 1)[1]
    assert "Wilson 95% interval of all rollouts pooled: skills (0/120)" in text
