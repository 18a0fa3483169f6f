import pytest

from torchrl_skills.recipes import cli


def test_unknown_job_lists_jobs():
    with pytest.raises(ValueError, match=r"unknown job 'nope'.*collect-demos"):
        cli.load_job("nope")


def test_cli_rejects_unknown_job(capsys):
    with pytest.raises(SystemExit):
        cli.main(["nope"])
    assert "valid jobs" in capsys.readouterr().err


def test_list_runs(capsys):
    assert cli.main(["list"]) == 0


def test_overrides_may_follow_options(capsys):
    assert cli.main(["env-tour", "--preset", "smoke", "--show", "log.backend=none"]) == 0
    assert '"backend": "none"' in capsys.readouterr().out


def test_bad_input_in_a_job_is_one_clear_line(capsys, tmp_path):
    rc = cli.main(["collect-demos", "--preset", "smoke", "tasks=[robosuite/Nope]", f"out_dir={tmp_path / 'd'}",
                   "logger=none"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "unknown task 'robosuite/Nope'" in err and "robosuite/Lift" in err and "Traceback" not in err


def test_a_missing_optional_dependency_is_one_line_with_its_install_command(capsys, tmp_path, monkeypatch):
    """A LIBERO task outside the LIBERO profile: the error names the install command, no traceback."""
    from torchrl_skills.envs.libero import libero_available

    if libero_available():
        pytest.skip("LIBERO is importable here: the missing-dependency path cannot be reached")
    monkeypatch.chdir(tmp_path)
    task = "libero/libero_10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
    rc = cli.main(["env-tour", "--preset", "smoke", f"tasks=[{task}]", "log.backend=none"])
    err = capsys.readouterr().err
    assert rc == 2 and "scripts/install_libero.sh" in err and "Traceback" not in err


@pytest.mark.parametrize("job", sorted(cli.JOBS))
def test_every_job_help_lists_its_documented_fields(job, capsys):
    from torchrl_skills.utils.config import describe_config

    assert cli.main([job, "--help"]) == 0
    out = capsys.readouterr().out
    module = cli.load_job(job)
    assert f"torchrl-skills {job}" in out and all(f"  {p} " in out for p in module.PRESETS)
    rows = describe_config(module.PRESETS["cpu" if "cpu" in module.PRESETS else next(iter(module.PRESETS))]())
    for name, _, doc in rows:
        assert doc, f"{job}: config field {name} has no documentation"
        assert name in out and doc in out
    example = out.strip().splitlines()[-1]  # the printed example override must parse
    assert example.startswith(f"example: torchrl-skills {job}")
    if "--preset " in example:
        cli.make_config(job, example.split("--preset ")[1].split()[0], example.split()[-1:])
    else:  # a job whose arguments are paths (verify)
        assert getattr(module, "EXAMPLE", None) and example.endswith(module.EXAMPLE)


def test_top_level_help_lists_jobs(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "study-shift" in out and "--help lists a job's fields" in out


def test_summary_json_is_valid_with_nan(capsys, monkeypatch, tmp_path):
    import json
    import math

    monkeypatch.chdir(tmp_path)  # the CLI's log file goes under the preset's run_dir
    module = cli.load_job("env-tour")
    monkeypatch.setattr(module, "main", lambda cfg: {"loss": math.nan, "nested": [1.0, math.inf], "ok": 2})
    assert cli.main(["env-tour", "--preset", "smoke"]) == 0
    out = json.loads(capsys.readouterr().out)  # strict JSON: NaN would not parse in other tools
    assert out == {"loss": None, "nested": [1.0, None], "ok": 2}


def test_terminal_gets_every_nth_epoch_and_the_run_log_gets_all(tmp_path):
    """issue 15: a 20-metric INFO line per epoch drowned the terminal; now every ceil(epochs/10)-th epoch."""
    import os
    import subprocess
    import sys

    from torchrl_skills.testing import write_multitask_demos

    write_multitask_demos(tmp_path / "runs" / "smoke" / "demos", per_task=1)
    proc = subprocess.run(
        [sys.executable, "-m", "torchrl_skills.recipes.cli", "pretrain-skills", "--preset", "smoke", "log.backend=none",
         "optim.epochs=12", "segmentation_demos=0"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    logged = (tmp_path / "runs" / "smoke" / "pretrain-skills" / "torchrl-skills.log").read_text()
    assert [e for e in range(1, 13) if f"pretrain-skills epoch {e}/12:" in logged] == list(range(1, 13))
    assert [e for e in range(1, 13) if f"pretrain-skills epoch {e}/12:" in proc.stderr] == [2, 4, 6, 8, 10, 12]
    assert "full log in runs/smoke/pretrain-skills/torchrl-skills.log" in proc.stderr


@pytest.mark.parametrize("job", sorted(cli.COMMON_ALIASES))
def test_common_vocabulary_reaches_each_jobs_own_fields(job):
    """log.run_dir / log.backend / optim.num_threads work in every job (docs/skills.md passes them to the pipeline)."""
    from torchrl_skills.utils.config import config_to_dict

    values = {"log.run_dir": "runs/alias-check", "log.backend": "csv", "optim.num_threads": "1"}
    for alias, target in cli.COMMON_ALIASES[job].items():
        cfg = config_to_dict(cli.make_config(job, "smoke", [f"{alias}={values[alias]}"]))
        for t in (target,) if isinstance(target, str) else target:
            node = cfg
            for part in t.split("."):
                node = node[part]
            assert str(node) == values[alias], (job, alias, t)
