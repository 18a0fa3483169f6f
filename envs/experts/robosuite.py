"""Scripted closed-loop experts for robosuite tasks, built from shared skills.

Every task is one :class:`~torchrl_skills.envs.experts.tasks.PickPlacePlan` (see
:mod:`torchrl_skills.envs.experts.tasks`): which object to take, where to hold it (grasp point and
finger axis in the object's frame) and where to put it. The expert reads the plan the env built at
its last reset (``env.task_plan``), so it aims for exactly the goal the env reports in its
object-state slots and checks for success. The same state machine runs every task,
with the skills *reach above -> descend -> grasp -> lift -> carry -> lower -> release -> retreat*:

* the arm action is ``clip(gain * (target - eef), -1, 1)`` on the OSC_POSE position deltas;
* the orientation servo keeps the gripper pointing down and turns its finger axis onto the
  object's grasp axis (parallel-jaw symmetry: the nearest of ±axis);
* while carrying and lowering the target is the *object's* goal position (the eef target is
  ``eef + goal - object``), so off-centre grasps still land on the goal, and a nut is turned to
  line up with its peg;
* if the object slips out of the gripper while lifting or carrying, the machine starts over from
  *reach above* (closed loop, not a replayed trajectory).

It reads the privileged robosuite observation ``env.raw_obs`` (``<obj>_pos``, ``<obj>_quat``,
``robot0_eef_pos``, ``robot0_eef_quat``) and static scene facts from ``env.base_env`` (bin
placement, peg positions, object sizes).

**Phases.** The machine's phase per step is exposed as :attr:`RobosuiteExpert.action_phase` (the phase
in which the last action was chosen; names in :data:`PHASE_NAMES`). With ``record_phase=True`` the
expert also writes it under ``("expert", "phase")`` (int64, one per step) next to the action.

Reference:
    Zhu et al., "robosuite: A Modular Simulation Framework and Benchmark for Robot Learning" (tasks
    and OSC_POSE controller).
"""
from __future__ import annotations

import logging

import numpy as np

from .base import ScriptedPolicy
from .tasks import ROBOSUITE_TASKS, PickPlacePlan, _half_height, _quat2mat, build_plan

__all__ = ["RobosuiteExpert", "PickPlacePlan", "ROBOSUITE_TASKS", "PHASE_NAMES"]

log = logging.getLogger(__name__)

# phases of the state machine
REACH, DESCEND, GRASP, LIFT, CARRY, LOWER, RELEASE, RETREAT, HOLD, TIP = range(10)
#: names of the state machine's phases, indexed by the phase ids recorded under ``("expert", "phase")``.
PHASE_NAMES = ("reach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat", "hold", "tip")


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-6:  # angle ~ pi: axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1) / 2, 0, None))
        return axis * angle
    return axis / norm * angle


def _horizontal(v: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


class RobosuiteExpert(ScriptedPolicy):
    """Scripted pick-and-place expert for a robosuite task (see the module docstring).

    Args:
        env: a :class:`~torchrl_skills.envs.robosuite.RobosuiteEnv` (or a TransformedEnv around one).

    Keyword Args:
        variation, seed, noise, action_key, record_phase: see :class:`~torchrl_skills.envs.experts.base.ScriptedPolicy`.
        task: override the task name (default: ``env.task``).

    Raises:
        ValueError: a task with no expert (the supported tasks are listed).

    Examples:
        >>> from torchrl_skills.envs.robosuite import RobosuiteEnv  # doctest: +SKIP
        >>> env = RobosuiteEnv("Lift", cameras=())  # doctest: +SKIP
        >>> expert = RobosuiteExpert(env, seed=0)  # doctest: +SKIP
        >>> td = env.rollout(200, expert, break_when_any_done=True)  # doctest: +SKIP
        >>> td["action"].shape[-1]  # doctest: +SKIP
        7
    """

    #: tolerances (m / rad) of the phase transitions
    reach_tol = 0.015
    yaw_tol = 0.08
    descend_tol = 0.008
    place_xy_tol = 0.012
    #: give up on a phase after this many steps (then continue with the next one)
    phase_timeout = 80

    phase_names = PHASE_NAMES

    def __init__(self, env, *, variation=None, seed: int = 0, noise: float = 0.0, action_key=None,
                 record_phase: bool = False, task: str | None = None):
        super().__init__(env, variation=variation, seed=seed, noise=noise, action_key=action_key,
                         record_phase=record_phase)
        self.task = task if task is not None else getattr(self.env, "task", None)
        if self.task not in ROBOSUITE_TASKS:
            raise ValueError(
                f"no robosuite expert for task {self.task!r}; supported tasks: {sorted(ROBOSUITE_TASKS)}"
            )
        self._reset_machine()

    # -------------------------------------------------------------- plumbing
    @property
    def sim_env(self):
        return self.env.base_env

    def _sim_step_counter(self) -> int | None:
        elapsed = getattr(self.env, "_elapsed", None)  # the wrapper's step count (reset with each episode)
        if elapsed is not None:
            return int(elapsed)
        return int(getattr(self.sim_env, "timestep", 0))

    def _reset_machine(self) -> None:
        self.plan: PickPlacePlan | None = None  # taken from the env (or built) at the episode's first action
        self.phase = REACH
        self.action_phase = REACH
        self.phase_steps = 0
        self.pause_left = 0
        self.grip = -1.0
        self._anchor = None  # fixed eef target of the release/retreat/hold phases
        self._yaw_goal = None  # finger axis held while carrying
        self._place_yaw = None  # object yaw to reach while carrying (nuts)
        self._grasp_rel = None  # object - eef right after grasping
        self._wobble = np.zeros(3)
        self._last_obj_z = None
        self._stall = 0
        self.regrasps = 0

    def _goto(self, phase: int) -> None:
        v = self.variation
        log.debug("expert %s: %s -> %s", self.task, PHASE_NAMES[self.phase], PHASE_NAMES[phase])
        self.phase = phase
        self.phase_steps = 0
        self._stall = 0
        if phase == REACH:
            self._place_yaw = None
        self._last_obj_z = None
        if v.pause_prob > 0 and v.pause_steps[1] > 0 and self._rng.random() < v.pause_prob:
            self.pause_left = int(self._rng.integers(v.pause_steps[0], v.pause_steps[1] + 1))

    # ------------------------------------------------------------- geometry
    def _object(self, raw):
        pos = np.asarray(raw[f"{self.plan.obj}_pos"], dtype=np.float64)
        rot = _quat2mat(raw[f"{self.plan.obj}_quat"])
        return pos, rot

    def _grasp_point(self, pos, rot) -> np.ndarray:
        return pos + rot @ np.asarray(self.plan.grasp_point) + np.asarray(self.variation.grasp_offset)

    def _finger_goal(self, rot_obj: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        """The object grasp axis (horizontal, sign nearest to the current finger axis)."""
        best, best_dot = None, -np.inf
        for a in self.plan.grasp_axes:
            axis = _horizontal(rot_obj @ np.asarray(a, dtype=np.float64))
            for cand in (axis, -axis):
                d = float(cand @ fingers)
                if d > best_dot:
                    best, best_dot = cand, d
        return best

    def _orientation_action(self, rot_eef: np.ndarray, finger_goal: np.ndarray) -> tuple[np.ndarray, float]:
        down = np.array([0.0, 0.0, -1.0])
        y = finger_goal - (finger_goal @ down) * down
        y /= np.linalg.norm(y)
        desired = np.stack([np.cross(y, down), y, down], axis=1)
        err = _rotvec(desired @ rot_eef.T)
        yaw_err = float(np.arccos(np.clip(_horizontal(rot_eef[:, 1]) @ y, -1, 1)))
        return np.clip(2.0 * err, -1.0, 1.0), yaw_err

    # ------------------------------------------------------------------ act
    def _ensure_plan(self, raw) -> None:
        """The env's plan of this episode (built at its reset); an own one when the expert runs another task."""
        if self.plan is not None:
            return
        plan = getattr(self.env, "task_plan", None)
        if plan is None or getattr(self.env, "task", None) != self.task:
            plan = build_plan(self.task, self.sim_env, raw)
        self.plan = plan
        self._obj_half_height = _half_height(self.sim_env, plan.obj)

    def _act(self, raw) -> np.ndarray:
        self._ensure_plan(raw)
        self.action_phase = self.phase
        plan, v, env = self.plan, self.variation, self.sim_env
        eef = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        rot_eef = _quat2mat(raw["robot0_eef_quat"])
        fingers = _horizontal(rot_eef[:, 1])
        obj, rot_obj = self._object(raw)
        grasp = self._grasp_point(obj, rot_obj)
        finger_goal = self._finger_goal(rot_obj, fingers)
        carry_z = float(plan.carry_z(env, raw)) + v.carry_height
        self.phase_steps += 1

        if self.pause_left > 0:  # an operator's pause: hold still, keep the gripper as it is
            self.pause_left -= 1
            action = np.zeros(7)
            action[-1] = self.grip
            return action

        target = eef.copy()
        free_motion = True
        if self.phase == REACH:
            self.grip = -1.0
            target = grasp + np.array([0.0, 0.0, v.approach_height])
            rot_act, yaw_err = self._orientation_action(rot_eef, finger_goal)
            if (np.linalg.norm(target - eef) < self.reach_tol and yaw_err < self.yaw_tol) or self.phase_steps > self.phase_timeout:
                self._goto(DESCEND)
        elif self.phase == DESCEND:
            self.grip = -1.0
            target = grasp
            rot_act, _ = self._orientation_action(rot_eef, finger_goal)
            free_motion = False
            if np.linalg.norm(target - eef) < self.descend_tol or self.phase_steps > 40:
                self._goto(GRASP)
        elif self.phase == GRASP:
            self.grip = 1.0
            target = grasp
            rot_act, _ = self._orientation_action(rot_eef, finger_goal)
            free_motion = False
            if self.phase_steps >= v.grasp_steps:
                self._grasp_rel = rot_eef.T @ (obj - eef)
                self._yaw_goal = fingers
                self._goto(LIFT)
        elif self.phase in (LIFT, CARRY, LOWER):
            self.grip = 1.0
            if self._slipped(obj, eef, rot_eef):
                self.regrasps += 1
                log.debug("expert %s: object slipped (%s), regrasping", self.task, PHASE_NAMES[self.phase])
                self._goto(REACH)
                return self._act_hold(eef, rot_eef, fingers, grip=-1.0)
            yaw_goal = self._carry_yaw(rot_obj, fingers)
            rot_act, _ = self._orientation_action(rot_eef, yaw_goal)
            if self.phase == LIFT:
                obj_goal = np.array([obj[0], obj[1], carry_z])
                if plan.goal is None:
                    obj_goal[:2] = (rot_eef @ self._grasp_rel + eef)[:2]
                target = eef + obj_goal - obj
                if abs(obj[2] - carry_z) < 0.02 or self.phase_steps > self.phase_timeout:
                    if plan.goal is None:
                        self._anchor = target
                        self._goto(HOLD)
                    else:
                        self._goto(CARRY)
            elif self.phase == CARRY:
                goal = np.asarray(plan.goal(env, raw), dtype=np.float64)
                obj_goal = np.array([goal[0], goal[1], carry_z])
                target = eef + obj_goal - obj
                if np.linalg.norm((obj_goal - obj)[:2]) < self.place_xy_tol or self.phase_steps > 2 * self.phase_timeout:
                    self._goto(LOWER)
            else:  # LOWER
                free_motion = False
                goal = np.asarray(plan.goal(env, raw), dtype=np.float64)
                xy_err = np.linalg.norm((goal - obj)[:2])
                obj_goal = goal if xy_err < 2 * self.place_xy_tol else np.array([goal[0], goal[1], obj[2]])
                target = eef + obj_goal - obj
                stalled = self._stalled(obj[2])
                if abs(obj[2] - goal[2]) < 0.008 or stalled or self.phase_steps > self.phase_timeout:
                    self._anchor = eef.copy()
                    self._goto(RELEASE)
        elif self.phase == RELEASE:
            self.grip = -1.0
            target = self._anchor
            rot_act, _ = self._orientation_action(rot_eef, fingers)
            free_motion = False
            if self.phase_steps >= max(6, v.grasp_steps // 2):
                if plan.tip_toward is not None:
                    toward = np.asarray(plan.tip_toward(env, raw), dtype=np.float64)
                    sign = 1.0 if float(fingers[:2] @ (toward - obj[:2])) >= 0 else -1.0
                    self._anchor = eef + sign * plan.tip_distance * fingers
                    self._goto(TIP)
                else:
                    self._anchor = np.array([eef[0], eef[1], obj[2] + plan.release_clearance + 0.02])
                    self._goto(RETREAT)
        elif self.phase == TIP:
            # push with the (open) fingers 2.5 cm below the object's top, along the finger axis
            self.grip = -1.0
            top = obj[2] + self._obj_half_height
            target = np.array([self._anchor[0], self._anchor[1], min(eef[2], top - 0.025)])
            rot_act, _ = self._orientation_action(rot_eef, fingers)
            free_motion = False
            if np.linalg.norm(target - eef) < self.reach_tol or self.phase_steps > 40:
                self._anchor = np.array([eef[0], eef[1], obj[2] + plan.release_clearance + 0.02])
                self._goto(RETREAT)
        elif self.phase == RETREAT:
            self.grip = -1.0
            target = self._anchor
            rot_act, _ = self._orientation_action(rot_eef, fingers)
            if np.linalg.norm(target - eef) < self.reach_tol or self.phase_steps > self.phase_timeout:
                self._goto(HOLD)
        else:  # HOLD
            target = self._anchor if self._anchor is not None else eef
            rot_act, _ = self._orientation_action(rot_eef, fingers)
            free_motion = False

        pos_act = v.gain * (target - eef)
        if v.wobble > 0 and free_motion:
            self._wobble = 0.9 * self._wobble + np.sqrt(1 - 0.81) * self._rng.normal(0, v.wobble, 3)
            pos_act = pos_act + self._wobble
        norm = np.abs(pos_act).max()
        if norm > v.max_speed:
            pos_act = pos_act * (v.max_speed / norm)
        return np.concatenate([pos_act, rot_act, [self.grip]])

    def _act_hold(self, eef, rot_eef, fingers, grip: float) -> np.ndarray:
        rot_act, _ = self._orientation_action(rot_eef, fingers)
        return np.concatenate([np.zeros(3), rot_act, [grip]])

    def _carry_yaw(self, rot_obj: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        """Finger axis to hold while carrying: unchanged, or turned so the object's yaw snaps to the period."""
        period = self.plan.place_yaw_period
        if period is None or self.phase == LIFT:
            return fingers
        yaw = np.arctan2(rot_obj[1, 0], rot_obj[0, 0])
        if self._place_yaw is not None:
            delta = self._place_yaw - yaw
            c, s = np.cos(delta), np.sin(delta)
            return np.array([c * fingers[0] - s * fingers[1], s * fingers[0] + c * fingers[1], 0.0])
        # chosen once per carry: of the two nearest allowed yaws, the one that turns the grasp point (the handle) towards the
        # robot, so the gripper stays inside the arm's workspace over the peg
        cands = [np.floor(yaw / period) * period, np.ceil(yaw / period) * period]
        grasp_dir = np.asarray(self.plan.grasp_point[:2], dtype=np.float64)
        base = np.asarray(self.sim_env.robots[0].base_pos, dtype=np.float64)[:2]

        def reach(c):
            cs, sn = np.cos(c), np.sin(c)
            return float(np.array([cs * grasp_dir[0] - sn * grasp_dir[1], sn * grasp_dir[0] + cs * grasp_dir[1]]) @ (-base))

        self._place_yaw = float(min(cands, key=reach))
        delta = self._place_yaw - yaw
        c, s = np.cos(delta), np.sin(delta)
        return np.array([c * fingers[0] - s * fingers[1], s * fingers[0] + c * fingers[1], 0.0])

    def _slipped(self, obj: np.ndarray, eef: np.ndarray, rot_eef: np.ndarray) -> bool:
        """The object moved away from where it was held (in the gripper's frame)."""
        if self._grasp_rel is None or self.phase_steps < 4:
            return False
        return float(np.linalg.norm(rot_eef.T @ (obj - eef) - self._grasp_rel)) > 0.05

    def _stalled(self, z: float) -> bool:
        if self._last_obj_z is not None and abs(z - self._last_obj_z) < 5e-4:
            self._stall += 1
        else:
            self._stall = 0
        self._last_obj_z = z
        return self._stall >= 4
