"""Task registry: specs, lookups, filters, errors, make_env, the lazy MetaWorld hook."""
from __future__ import annotations

import importlib.util

import pytest

from torchrl_skills import keys
from torchrl_skills.envs import registry
from torchrl_skills.envs.experts import TASK_ENVS, supported_tasks
from torchrl_skills.envs.registry import (
    PAPER_A_SUITE,
    TASKS,
    TaskSpec,
    get_task,
    list_tasks,
    make_env,
    register_task,
    task_index,
)

ROBOSUITE = ["Lift", "Stack", "PickPlaceCan", "PickPlaceMilk", "PickPlaceBread", "PickPlaceCereal",
             "NutAssemblySquare", "NutAssemblyRound", "Door",
             "LiftHigh", "StackGreenOnRed", "PickPlaceCanToBreadBin", "PickPlaceMilkToCanBin"]
HELD_OUT = ["LiftHigh", "StackGreenOnRed", "PickPlaceCanToBreadBin", "PickPlaceMilkToCanBin"]


def test_robosuite_entries():
    names = [s.env_name for s in list_tasks(suite="robosuite")]
    assert names == ROBOSUITE
    for spec in list_tasks(suite="robosuite"):
        assert spec.name == f"robosuite/{spec.env_name}" and spec.suite == "robosuite"
        assert spec.horizon > 0 and spec.language_instruction and spec.objects
        assert set(spec.splits) <= {"train", "test"}
    assert get_task("Lift") is get_task("robosuite/Lift")
    assert [s.env_name for s in list_tasks(suite="robosuite", split="test")] == HELD_OUT
    assert task_index("robosuite/Door", suite="robosuite") == 8  # existing task ids are unchanged


def test_paper_a_suite():
    train, test = PAPER_A_SUITE["train"], PAPER_A_SUITE["test"]
    assert len(train) + len(test) >= 12 and len(test) >= 4 and not set(train) & set(test)
    assert [s.name for s in list_tasks(suite="robosuite", split="test", with_expert=True)] == test
    assert [s.name for s in list_tasks(suite="robosuite", split="train", with_expert=True)] == train
    assert set(train + test) <= set(supported_tasks("robosuite"))
    assert "robosuite/Door" in [s.name for s in list_tasks(suite="robosuite", split="train")]
    for name in test:  # held-out variations run in a training task's robosuite env
        env_name = TASK_ENVS[get_task(name).env_name]
        assert f"robosuite/{env_name}" in train


def test_unknown_names_list_valid_ones():
    with pytest.raises(ValueError, match="registered tasks: .*robosuite/Lift"):
        get_task("robosuite/Lfit")
    with pytest.raises(ValueError, match="valid suites"):
        list_tasks(suite="bullet")
    with pytest.raises(ValueError, match="not in list_tasks"):
        task_index("robosuite/Lift", suite="robosuite", split="test")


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
    door = make_env("robosuite/Door", cameras=(), seed=0)  # no slot layout: the spec builds it with the raw one
    try:
        assert door.object_state_layout == "raw" and door.reset()[keys.OBJECT_STATE].shape[-1] != 23
    finally:
        door.close()
