"""The task table every env wrapper reads: :class:`TaskSpec` and :data:`TASKS` (a leaf of ``torchrl_skills.envs``).

:mod:`torchrl_skills.envs.registry` owns the table (it registers the MetaWorld and LIBERO tasks into it and builds
envs from it); the wrappers only read it, so they never import the registry.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["TaskSpec", "TASKS"]


@dataclass(frozen=True)
class TaskSpec:
    """Everything needed to build one task's env and to describe it.

    Args:
        name: registry name, ``"<suite>/<task>"``.
        suite: ``"robosuite"`` or ``"metaworld"``.
        env_name: the task name the builder takes: a robosuite env class or a variation of one
            (``"LiftHigh"``), a MetaWorld env name.
        language_instruction: the task text put in ``"language_instruction"``.
        horizon: default episode length (truncation), in env steps.
        splits: the splits the task belongs to (``"train"``, ``"test"``, ...).
        objects: the task objects' body names (what the colour shift recolours by default).
        kwargs: extra keyword arguments for the env constructor.
        builder: ``"module:attr"`` of the env class / factory; called as ``builder(task=env_name, **kwargs)``.
    """

    name: str
    suite: str
    env_name: str
    language_instruction: str
    horizon: int
    splits: tuple[str, ...] = ("train",)
    objects: tuple[str, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    builder: str = "torchrl_skills.envs.robosuite:RobosuiteEnv"

    def __post_init__(self):
        if "/" not in self.name:
            raise ValueError(f"TaskSpec name {self.name!r} must be '<suite>/<task>', e.g. 'robosuite/Lift'")
        if self.horizon <= 0:
            raise ValueError(f"TaskSpec {self.name!r}: horizon must be > 0, got {self.horizon}")
        if isinstance(self.splits, str):
            raise TypeError(f"TaskSpec {self.name!r}: splits must be a tuple of names, got the string {self.splits!r}")


def _rs(env_name, instruction, horizon, splits, objects, **kwargs):
    return TaskSpec(f"robosuite/{env_name}", "robosuite", env_name, instruction, horizon, splits, objects, kwargs)


#: name -> TaskSpec, in registration order (the order defines :func:`task_index`).
TASKS: dict[str, TaskSpec] = {
    s.name: s
    for s in [
        _rs("Lift", "lift the red cube", 200, ("train",), ("cube_main",)),
        _rs("Stack", "stack the red cube on top of the green cube", 400, ("train",), ("cubeA_main", "cubeB_main")),
        _rs("PickPlaceCan", "pick up the can and place it in its bin", 400, ("train",), ("Can_main",)),
        _rs("PickPlaceMilk", "pick up the milk carton and place it in its bin", 400, ("train",), ("Milk_main",)),
        _rs("PickPlaceBread", "pick up the bread and place it in its bin", 400, ("train",), ("Bread_main",)),
        _rs("PickPlaceCereal", "pick up the cereal box and place it in its bin", 400, ("train",), ("Cereal_main",)),
        _rs("NutAssemblySquare", "fit the square nut onto the square peg", 400, ("train",), ("SquareNut_main",)),
        _rs("NutAssemblyRound", "fit the round nut onto the round peg", 400, ("train",), ("RoundNut_main",)),
        _rs("Door", "turn the handle and open the door", 300, ("train",), ("Door_main",), object_state_layout="raw"),
        # variations (held out): robosuite envs with another goal, checked by the task plan's own success
        _rs("LiftHigh", "lift the red cube high above the table", 130, ("test",), ("cube_main",)),
        _rs("StackGreenOnRed", "stack the green cube on top of the red cube", 200, ("test",), ("cubeA_main", "cubeB_main")),
        _rs("PickPlaceCanToBreadBin", "pick up the can and place it in the bread's bin", 250, ("test",), ("Can_main",)),
        _rs("PickPlaceMilkToCanBin", "pick up the milk carton and place it in the can's bin", 350, ("test",), ("Milk_main",)),
    ]
}

