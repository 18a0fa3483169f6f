"""Task registry: specs, lookups, filters, errors, make_env, the lazy MetaWorld hook."""
from __future__ import annotations

import importlib.util

import pytest

from torchrl_skills import keys
from torchrl_skills.envs import registry
from torchrl_skills.envs.registry import TASKS, TaskSpec, get_task, list_tasks, make_env, register_task, task_index

ROBOSUITE = ["Lift", "Stack", "PickPlaceCan", "PickPlaceMilk", "PickPlaceBread", "PickPlaceCereal",
             "NutAssemblySquare", "NutAssemblyRound", "Door"]


def test_robosuite_entries():
    names = [s.env_name for s in list_tasks(suite="robosuite")]
    assert names == ROBOSUITE
    for spec in list_tasks(suite="robosuite"):
        assert spec.name == f"robosuite/{spec.env_name}" and spec.suite == "robosuite"
        assert spec.horizon > 0 and spec.language_instruction and spec.objects
        assert set(spec.splits) <= {"train", "test"}
    assert get_task("Lift") is get_task("robosuite/Lift")
    assert [s.env_name for s in list_tasks(suite="robosuite", split="test")] == ["Lift", "PickPlaceCan"]
    assert task_index("robosuite/Door", suite="robosuite") == 8


def test_unknown_names_list_valid_ones():
    with pytest.raises(ValueError, match="registered tasks: .*robosuite/Lift"):
        get_task("robosuite/Lfit")
    with pytest.raises(ValueError, match="valid suites"):
        list_tasks(suite="bullet")
    with pytest.raises(ValueError, match="not in list_tasks"):
        task_index("robosuite/Lift", suite="robosuite", split="train")


def test_task_spec_validation_and_register():
    with pytest.raises(ValueError, match="<suite>/<task>"):
        TaskSpec("Lift", "robosuite", "Lift", "x", 10)
    with pytest.raises(ValueError, match="horizon"):
        TaskSpec("a/b", "robosuite", "Lift", "x", 0)
    with pytest.raises(TypeError, match="tuple"):
        TaskSpec("a/b", "robosuite", "Lift", "x", 10, splits="train")
    spec = TaskSpec("robosuite/LiftShort", "robosuite", "Lift", "lift the red cube quickly", 20, ("extra",))
    try:
        register_task(spec)
        assert get_task("robosuite/LiftShort") is spec
        with pytest.raises(ValueError, match="already registered"):
            register_task(TaskSpec("robosuite/LiftShort", "robosuite", "Lift", "other", 20))
        assert [s.name for s in list_tasks(split="extra")] == ["robosuite/LiftShort"]
    finally:
        TASKS.pop("robosuite/LiftShort", None)


def test_metaworld_hook_is_lazy_and_tolerant():
    has_module = importlib.util.find_spec("torchrl_skills.envs.metaworld") is not None
    specs = list_tasks(suite="metaworld")
    if not has_module:
        assert specs == []
        return
    assert specs and all(s.name.startswith("metaworld/") and s.suite == "metaworld" for s in specs)
    assert registry._metaworld_loaded


def test_make_env_robosuite():
    env = make_env("robosuite/PickPlaceCan", cameras=(), seed=0, task_id=2)
    try:
        td = env.reset()
        assert env.horizon == 400 and env.task == "PickPlaceCan"
        assert td[keys.LANGUAGE] == "pick up the can and place it in its bin"
        assert td[keys.TASK_ID].item() == 2
    finally:
        env.close()
