"""End to end in the LIBERO profile: LIBERO-layout HDF5 files → import_libero → pretrain-skills --preset
libero-smoke → eval --preset libero-smoke (protocol=libero) in the real LIBERO env, 2 short rollouts.

This is where the keys and shapes of LIBERO data and LIBERO envs must agree: the model trains on the imported
``image`` / ``wrist_image`` (3×128×128 uint8) / ``state`` (9) / ``task_id`` and acts on what ``LiberoEnv`` returns.
Skipped where LIBERO is not importable. About 1.5 minutes on a 2-core CPU (the env build and the two resets).
"""
import json

import pytest

from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT, libero_available, libero_task_names

if not libero_available():
    pytest.skip("LIBERO is not importable: install the LIBERO profile (scripts/install_libero.sh) and run "
                "`scripts/with_libero.sh .venv/bin/python -m pytest tests/libero`", allow_module_level=True)

from torchrl_skills.data import DemoDataset, import_libero  # noqa: E402
from torchrl_skills.recipes import evaluate as E  # noqa: E402
from torchrl_skills.recipes.cli import main as cli_main  # noqa: E402
from torchrl_skills.recipes.cli import make_config  # noqa: E402
from torchrl_skills.testing import write_libero_hdf5  # noqa: E402

HELDOUT = PAPER_A_LIBERO_HELDOUT[0]
TRAIN = libero_task_names("libero_90")[0]


def test_libero_files_to_pretrain_skills_to_eval_protocol_libero(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    files = tmp_path / "libero_90"
    files.mkdir()
    for i, task in enumerate((TRAIN, HELDOUT)):
        write_libero_hdf5(files / f"{task}_demo.hdf5", 2, lengths=[8, 6], seed=i,
                          language=task.split("_", 2)[2].replace("_", " "))
    cfg = make_config("pretrain-skills", "libero-smoke")
    ds = import_libero(sorted(files.glob("*_demo.hdf5")), cfg.data.root)
    assert sorted(t["name"] for t in ds.metadata["tasks"]) == sorted([TRAIN, HELDOUT])

    assert cli_main(["pretrain-skills", "--preset", "libero-smoke"]) == 0, capsys.readouterr().err[-2000:]
    pre = json.loads(capsys.readouterr().out)
    assert pre["epochs"] == 2 and pre["checkpoint"].endswith("ckpt_0002.pt")

    # the preset keeps the protocol's real numbers; the test shortens them
    ev = make_config("eval", "libero-smoke")
    assert E.resolved(ev) == {"num_rollouts": 20, "max_steps": 600, "image_size": 128, "seed": 0, "seeding": "offset"}
    assert ev.tasks == [f"libero/libero_90/{HELDOUT}"] and ev.checkpoint == cfg.log.run_dir
    rc = cli_main(["eval", "--preset", "libero-smoke", "num_rollouts=2", "max_steps=3"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    out = json.loads(captured.out)
    task = out["tasks"][f"libero/libero_90/{HELDOUT}"]
    assert out["kind"] == "skills" and out["protocol"] == "libero" and out["seeding"] == "offset"
    assert task["rollout_seeds"] == [0, 1]  # = init states 0 and 1
    assert task["rollout_length"] == [3, 3] and task["faults"] == {}
    assert task["task_id"] == DemoDataset.open(cfg.data.root).task_id(HELDOUT)
    assert task["num_rollouts"] == 2 and task["ci_low"] <= task["success"] <= task["ci_high"]
    assert (tmp_path / "runs" / "libero-smoke" / "eval" / "eval.csv").is_file()
