"""What each robosuite task asks: one :class:`PickPlacePlan` per task, read by the env *and* its expert.

A plan names the object to manipulate, where to hold it, where it must go (the *place target*),
an optional second object, and the task's own success check. Two readers share it, so a goal is
written once:

* :class:`~torchrl_skills.envs.robosuite.RobosuiteWrapper` builds the plan at every reset (from the
  reset observation, so a Lift target can be "the start position + lift height") and derives from it
  the task-agnostic ``("observation", "object_state")`` slots and the ``success`` flag;
* :class:`~torchrl_skills.envs.experts.robosuite.RobosuiteExpert` drives its state machine to the
  same goal and carry height.

Tasks are robosuite envs or **variations** of them (another lift height, the other cube on top,
another bin quadrant): :data:`TASK_ENVS` maps a variation to the robosuite env it runs in, and its
plan carries a ``success`` function that replaces robosuite's ``_check_success``.

Examples:
    >>> robosuite_env_name("LiftHigh"), robosuite_env_name("PickPlaceCan")
    ('Lift', 'PickPlaceCan')
    >>> len(ROBOSUITE_TASKS) >= 12
    True
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__all__ = ["PickPlacePlan", "ROBOSUITE_TASKS", "TASK_ENVS", "build_plan", "robosuite_env_name"]


def _quat2mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a robosuite (x, y, z, w) quaternion."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class PickPlacePlan:
    """What one task asks of the pick-and-place state machine (and what the env reports about it).

    Args:
        obj: prefix of the object's entries in ``raw_obs`` (``<obj>_pos``, ``<obj>_quat``).
        grasp_point: grasp point in the object's frame (m), e.g. a nut's handle.
        grasp_axes: object-frame directions (3-vectors) the fingers may close along; the one closest
            (up to sign) to the current finger direction is used.
        goal: ``fn(base_env, raw_obs) -> xyz`` of the object's position when released, or None to
            just lift and hold (Lift).
        carry_z: ``fn(base_env, raw_obs) -> z`` of the object while carrying (or the lift height).
        place_yaw_period: if set (radians), the object is turned while carrying so that its yaw
            becomes a multiple of this (a square nut on a square peg: pi / 2).
        release_clearance: the eef must be this far (m) above the object after releasing.
        tip_toward: ``fn(base_env, raw_obs) -> xy``: after releasing, push the object over with a finger,
            along the finger axis, towards this point (a tall box that must end up lying down).
        tip_distance: how far (m) the finger pushes when tipping.
        target: ``fn(base_env, raw_obs) -> xyz``: the place target reported in the object-state slots;
            default ``goal``.
        second_obj: ``raw_obs`` prefix of a second object the task involves (Stack: the other cube).
        success: ``fn(base_env, raw_obs) -> bool`` replacing robosuite's ``_check_success`` (variations);
            None keeps robosuite's check.
    """

    obj: str
    grasp_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grasp_axes: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    goal: Callable | None = None
    carry_z: Callable | None = None
    place_yaw_period: float | None = None
    release_clearance: float = 0.12
    tip_toward: Callable | None = None
    tip_distance: float = 0.10
    target: Callable | None = None
    second_obj: str | None = None
    success: Callable | None = field(default=None, repr=False)

    def place_target(self, env, raw) -> np.ndarray:
        """The place target (xyz): ``target`` if set, else ``goal``.

        Raises:
            ValueError: the plan has neither.
        """
        fn = self.target if self.target is not None else self.goal
        if fn is None:
            raise ValueError(f"plan for {self.obj!r} has no place target (neither `target` nor `goal`)")
        return np.asarray(fn(env, raw), dtype=np.float64)

    def check_success(self, env, raw) -> bool:
        """The task's success: the plan's own check, else robosuite's ``env._check_success()``."""
        if self.success is not None:
            return bool(self.success(env, raw))
        return bool(env._check_success())


# -------------------------------------------------------------------- scene facts
def _table_z(env) -> float:
    return float(np.asarray(getattr(env, "table_offset", (0, 0, 0.8)))[2])


def _half_height(env, obj_name: str) -> float:
    """Half the height of a robosuite object (its first contact geom's box/cylinder size)."""
    model = env.sim.model
    objs = list(getattr(env, "objects", [])) + list(getattr(env, "nuts", []))
    objs += [getattr(env, a) for a in ("cube", "cubeA", "cubeB") if hasattr(env, a)]
    for obj in objs:
        if obj.name == obj_name:
            gid = model.geom_name2id(obj.contact_geoms[0])
            return float(model.geom_aabb[gid][5])
    return 0.02


def _horizontal_radius(env, obj_name: str) -> float:
    """Half the diagonal of an object's horizontal footprint (its reach whatever its yaw)."""
    model = env.sim.model
    obj = next(o for o in env.objects if o.name == obj_name)
    half = np.sort(np.asarray(model.geom_aabb[model.geom_name2id(obj.contact_geoms[0])][3:], dtype=np.float64))
    return float(np.hypot(half[0], half[1]))


def _thin_axes(env, obj_name: str, both_if_square: float = 0.1) -> tuple:
    """Body-frame horizontal direction(s) of an object's thinnest side (where fingers close).

    Mesh geoms are re-framed by MuJoCo, so the box's axes are read from the geom, not the body.
    Both horizontal axes are returned when the sides differ by less than ``both_if_square``.
    """
    model = env.sim.model
    obj = next(o for o in env.objects if o.name == obj_name)
    gid = model.geom_name2id(obj.contact_geoms[0])
    half = np.asarray(model.geom_aabb[gid][3:], dtype=np.float64)
    rel = _quat2mat(np.roll(np.asarray(model.geom_quat[gid], dtype=np.float64), -1))  # wxyz -> xyzw
    horiz = [k for k in range(3) if abs(rel[2, k]) < 0.5]  # geom axes lying in the body's xy plane
    horiz.sort(key=lambda k: half[k])
    axes = [tuple(rel[:, horiz[0]])]
    if len(horiz) > 1 and half[horiz[1]] - half[horiz[0]] < both_if_square * half[horiz[0]]:
        axes.append(tuple(rel[:, horiz[1]]))
    return tuple(axes)


def _object_index(env, name: str) -> int:
    return [o.name for o in env.objects].index(name)


def _bin_quadrant(env, bin_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) xy corners of a target bin quadrant (default: the env's object's), as ``PickPlace.not_in_bin``."""
    i = env.object_id if bin_id is None else bin_id
    x_low, y_low = float(env.bin2_pos[0]), float(env.bin2_pos[1])
    if i in (0, 2):
        x_low -= env.bin_size[0] / 2
    if i < 2:
        y_low -= env.bin_size[1] / 2
    return np.array([x_low, y_low]), np.array([x_low + env.bin_size[0] / 2, y_low + env.bin_size[1] / 2])


# -------------------------------------------------------------------- goals
def _pickplace_goal(obj: str, bin_of: str | None = None):
    """The point of the target bin quadrant nearest the robot, clear of its walls.

    It is ``max(4.5 cm, object horizontal radius + 1.5 cm)`` inside the walls, so a wide box does not
    land on a wall. The quadrant's centre (``target_bin_placements``) is at the edge of the Panda's
    workspace at carry height; its near corner is not. ``bin_of`` names the object whose quadrant is
    the target (default: ``obj``'s own).
    """

    def goal(env, raw):
        low, high = _bin_quadrant(env, _object_index(env, bin_of or obj))
        margin = max(0.045, _horizontal_radius(env, obj) + 0.015)
        base = np.asarray(env.robots[0].base_pos, dtype=np.float64)
        xy = np.clip(base[:2], low + margin, high - margin)
        z = float(env.bin2_pos[2]) + _half_height(env, obj) + 0.04
        return np.array([xy[0], xy[1], z])

    return goal


def _quadrant_centre(env, raw):
    low, high = _bin_quadrant(env)
    return (low + high) / 2


def _pickplace_carry(env, raw):
    return float(env.bin2_pos[2]) + 0.25


def _stack_goal(bottom: str):
    def goal(env, raw):
        # the two cubes' half sizes (2 and 2.5 cm) plus 8 mm of clearance
        return np.asarray(raw[f"{bottom}_pos"], dtype=np.float64) + np.array([0.0, 0.0, 0.025 + 0.02 + 0.008])

    return goal


def _stack_carry(bottom: str):
    def carry(env, raw):
        return float(raw[f"{bottom}_pos"][2]) + 0.12

    return carry


def _nut_goal(peg: int):
    def goal(env, raw):
        body = env.peg1_body_id if peg == 0 else env.peg2_body_id
        pos = np.array(env.sim.data.body_xpos[body], dtype=np.float64)
        return np.array([pos[0], pos[1], _table_z(env) + 0.025])

    return goal


def _nut_carry(env, raw):
    # peg tops are at 0.85 + 0.1 m; carry the nut 6 cm above them
    return 0.95 + 0.06


# -------------------------------------------------------------------- success checks of variations
def _grasping(env, obj_attr: str) -> bool:
    return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=getattr(env, obj_attr)))


def _lift_success(target_z: float, tol: float = 0.01):
    """Cube at least ``target_z - tol`` high and held in the gripper."""

    def success(env, raw):
        return float(raw["cube_pos"][2]) >= target_z - tol and _grasping(env, "cube")

    return success


def _stack_success(top: str, bottom: str):
    """``top`` resting on ``bottom``: above it by about their half sizes, centred within 2.5 cm, touching, released."""

    def success(env, raw):
        t, b = np.asarray(raw[f"{top}_pos"]), np.asarray(raw[f"{bottom}_pos"])
        above = float(t[2] - b[2]) > _half_height(env, top) + _half_height(env, bottom) - 0.01
        centred = float(np.linalg.norm(t[:2] - b[:2])) < 0.025
        return above and centred and env.check_contact(getattr(env, top), getattr(env, bottom)) and not _grasping(env, top)

    return success


def _bin_success(obj: str, bin_of: str):
    """``obj`` inside ``bin_of``'s quadrant, low enough (``PickPlace.not_in_bin``) and released (eef > 4.2 cm away,
    robosuite's ``r_reach < 0.6``)."""

    def success(env, raw):
        pos = np.asarray(raw[f"{obj}_pos"], dtype=np.float64)
        eef = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        released = 1 - np.tanh(10.0 * np.linalg.norm(eef - pos)) < 0.6
        return (not env.not_in_bin(pos, _object_index(env, bin_of))) and bool(released)

    return success


# -------------------------------------------------------------------- plans
def _plan_lift(height: float, check: bool = False):
    """Lift the cube ``height`` above its start position (recorded at reset); ``check``: the plan's own success."""

    def plan(env, raw0) -> PickPlacePlan:
        target = np.asarray(raw0["cube_pos"], dtype=np.float64) + np.array([0.0, 0.0, height])
        carry = float(target[2]) + (0.005 if check else 0.0)
        return PickPlacePlan(
            "cube", goal=None, carry_z=lambda env, raw: carry, target=lambda env, raw: target.copy(),
            success=_lift_success(float(target[2])) if check else None,
        )

    return plan


def _plan_stack(top: str, bottom: str, check: bool = False):
    def plan(env, raw0) -> PickPlacePlan:
        return PickPlacePlan(
            top, goal=_stack_goal(bottom), carry_z=_stack_carry(bottom), release_clearance=0.08, second_obj=bottom,
            success=_stack_success(top, bottom) if check else None,
        )

    return plan


def _plan_pickplace(obj: str, tip: bool = False, bin_of: str | None = None):
    """Put ``obj`` in ``bin_of``'s bin quadrant (default its own, checked by robosuite)."""

    def plan(env, raw0) -> PickPlacePlan:
        # tall objects (Cereal, Milk) are held 3 cm below their top (the fingers reach no deeper)
        z = max(0.0, _half_height(env, obj) - 0.03)
        return PickPlacePlan(
            obj, grasp_point=(0.0, 0.0, z), grasp_axes=_thin_axes(env, obj), goal=_pickplace_goal(obj, bin_of),
            carry_z=_pickplace_carry, tip_toward=_quadrant_centre if tip else None,
            success=_bin_success(obj, bin_of) if bin_of is not None else None,
        )

    return plan


def _plan_nut(obj: str, handle: float, peg: int, period):
    def plan(env, raw0) -> PickPlacePlan:
        return PickPlacePlan(
            obj, grasp_point=(handle, 0.0, 0.0), grasp_axes=((0.0, 1.0, 0.0),), goal=_nut_goal(peg), carry_z=_nut_carry,
            place_yaw_period=period,
        )

    return plan


#: Lift's lift height (m above the cube's start): about robosuite's carry height of table + 12 cm.
LIFT_HEIGHT = 0.10
#: LiftHigh's lift height (m above the cube's start).
LIFT_HIGH_HEIGHT = 0.15

#: task name -> plan factory ``fn(base_env, reset_raw_obs) -> PickPlacePlan``.
ROBOSUITE_TASKS: dict[str, Callable[[object, dict], PickPlacePlan]] = {
    "Lift": _plan_lift(LIFT_HEIGHT),
    "Stack": _plan_stack("cubeA", "cubeB"),
    # Can and Milk have square sections (either axis); Bread (4 x 4.8 cm) and Cereal (3 x 10 cm)
    # are grasped across their thin side.
    "PickPlaceCan": _plan_pickplace("Can"),
    "PickPlaceMilk": _plan_pickplace("Milk"),
    "PickPlaceBread": _plan_pickplace("Bread"),
    # an upright cereal box (15 cm tall) has its centre at the bin's 0.1 m success height limit:
    # it is pushed over after being released
    "PickPlaceCereal": _plan_pickplace("Cereal", tip=True),
    "NutAssemblySquare": _plan_nut("SquareNut", 0.054, 0, np.pi / 2),
    # the round nut fits whatever its yaw; it is turned like the square one to keep its handle (and the
    # gripper) on the robot side of the peg
    "NutAssemblyRound": _plan_nut("RoundNut", 0.06, 1, np.pi / 2),
    # ---- variations: another goal for the same skills, checked by the plan's own success
    "LiftHigh": _plan_lift(LIFT_HIGH_HEIGHT, check=True),
    "StackGreenOnRed": _plan_stack("cubeB", "cubeA", check=True),
    "PickPlaceCanToBreadBin": _plan_pickplace("Can", bin_of="Bread"),
    "PickPlaceMilkToCanBin": _plan_pickplace("Milk", bin_of="Can"),
}

#: variation -> the robosuite env it runs in (a task not listed runs in the robosuite env of its own name).
TASK_ENVS: dict[str, str] = {
    "LiftHigh": "Lift",
    "StackGreenOnRed": "Stack",
    "PickPlaceCanToBreadBin": "PickPlaceCan",
    "PickPlaceMilkToCanBin": "PickPlaceMilk",
}


def robosuite_env_name(task: str) -> str:
    """The robosuite env a task (or a variation) runs in."""
    return TASK_ENVS.get(task, task)


def build_plan(task: str, env, raw0: dict) -> PickPlacePlan:
    """The plan of ``task`` for the robosuite env ``env`` right after a reset whose observation is ``raw0``.

    Raises:
        ValueError: a task with no plan (the tasks with one are listed).
    """
    if task not in ROBOSUITE_TASKS:
        raise ValueError(f"no task plan for robosuite task {task!r}; tasks with one: {sorted(ROBOSUITE_TASKS)}")
    return ROBOSUITE_TASKS[task](env, raw0)
