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
