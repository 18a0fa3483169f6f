"""The chains the docs describe work preset for preset (issue 15): collect → pretrain → finetune → evaluate."""
from __future__ import annotations

import json

import pytest

from torchrl_skills.recipes.cli import main as cli_main
from torchrl_skills.recipes.cli import make_config

CONSUMERS = ["pretrain-skills", "finetune-skills", "train-bc", "pretrain-prise", "finetune-prise"]


@pytest.mark.parametrize("preset", ["smoke", "cpu"])
def test_every_consumer_reads_what_collect_demos_writes(preset):
    collect = make_config("collect-demos", preset)
    for job in CONSUMERS:
        cfg = make_config(job, preset)
        assert cfg.data.root == collect.out_dir, f"{job} --preset {preset} reads {cfg.data.root}, not {collect.out_dir}"
        assert set(cfg.data.tasks) <= set(collect.tasks), f"{job} --preset {preset} needs {cfg.data.tasks}"
        dataset_task = getattr(getattr(cfg, "eval", None), "dataset_task", "")
        assert not dataset_task or dataset_task in collect.tasks
    for pre, post in (("pretrain-skills", "finetune-skills"), ("pretrain-prise", "finetune-prise")):
        assert make_config(post, preset).pretrained == make_config(pre, preset).log.run_dir


def test_smoke_chain_runs_from_an_empty_directory(tmp_path, monkeypatch, capsys):
    """``collect-demos --preset smoke`` then each job's ``--preset smoke``: the documented first run."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert cli_main(["collect-demos", "--preset", "smoke", "logger=none"]) == 0
    for job in ["pretrain-skills", "finetune-skills", "train-bc", "pretrain-prise", "finetune-prise"]:
        capsys.readouterr()
        rc = cli_main([job, "--preset", "smoke", "log.backend=none"])
        captured = capsys.readouterr()
        assert rc == 0, f"{job}: {captured.err[-2000:]}"
        json.loads(captured.out)  # the summary is strict JSON
