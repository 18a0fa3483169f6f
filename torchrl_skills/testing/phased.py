"""Synthetic demos with known phases, for tests of the skill *mechanism* (no simulator, seconds to train on).

Each episode runs the phases 0 → 1 → … → P−1 in order, with random durations. In phase p the arm action is a
fixed direction ``d_p`` (a unit 6-vector, one per phase) times the episode's speed ``m_e`` (drawn per episode),
and the gripper is open (−1) in phase 0 and closed (+1) after it. The proprio integrates the actions
(``s_{t+1}[:6] = s_t[:6] + 0.1·a_t``, fingers at ±0.04), so:

* a recurrent subpolicy can read the last action off the proprio history and copy it: it needs no skill (the
  degenerate mode (ii) of Paper A's §3.5);
* a Markov subpolicy sees one proprio vector, which tells it neither the phase nor the speed: it must get both
  from (k, z), so a working model segments the episodes at the phase boundaries.

The object state holds the episode's speed and the task one-hot (what q and π^K may read, π^A never does).
``("expert", "phase")`` holds the true phase per step and the metadata ``"expert_phases"`` their names, as
collected robosuite demos do.

Examples:
    >>> import tempfile
    >>> from torchrl_skills import keys
    >>> ds = write_phased_demos(tempfile.mkdtemp() + "/demos", num_episodes=4)
    >>> ds.num_episodes, ds.metadata["expert_phases"]
    (4, ['phase_0', 'phase_1', 'phase_2'])
    >>> ep = ds.episode(0)
    >>> ep[keys.EXPERT_PHASE].dtype, ep[keys.STATE].shape[-1], ep[keys.OBJECT_STATE].shape[-1]
    (torch.int64, 9, 3)
"""
from __future__ import annotations

import os

import torch
from tensordict import TensorDict

from torchrl_skills import keys

__all__ = ["make_phased_episode", "write_phased_demos"]


def _directions(num_phases: int, seed: int = 1234) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(num_phases, 6, generator=g)
    return d / d.norm(dim=-1, keepdim=True)


def make_phased_episode(
    durations, speed: float, *, task: int = 0, num_tasks: int = 2, start=None, directions=None,
) -> TensorDict:
    """One episode: phase p lasts ``durations[p]`` steps; see the module docstring for the dynamics.

    Returns a ``[T]`` TensorDict with ``keys.STATE`` (9), ``keys.OBJECT_STATE`` (1 + num_tasks), ``keys.ACTION``
    (7), ``keys.EXPERT_PHASE`` and the done / success flags a collector writes.
    """
    durations = [int(d) for d in durations]
    if min(durations) < 1:
        raise ValueError(f"make_phased_episode: every duration must be >= 1, got {durations}")
    P = len(durations)
    d = _directions(P) if directions is None else directions
    phase = torch.cat([torch.full((n,), p, dtype=torch.int64) for p, n in enumerate(durations)])
    T = int(phase.numel())
    arm = (d[phase] * speed).clamp(-1, 1)
    grip = torch.where(phase > 0, 1.0, -1.0).unsqueeze(-1)
    action = torch.cat([arm, grip], -1).float()
    # the proprio holds the last arm action (a joint-velocity reading): zeros at t = 0
    vel = torch.cat([torch.zeros(1, 6), arm], 0)
    fingers = torch.where(torch.cat([grip[:1], grip]) > 0, 0.0, 0.04).expand(T + 1, 2)
    state = torch.cat([vel, fingers, torch.zeros(T + 1, 1)], -1).float()
    obj = torch.zeros(T + 1, 1 + num_tasks)
    obj[:, 0] = speed
    obj[:, 1 + task] = 1.0
    last = torch.zeros(T, 1, dtype=torch.bool)
    last[-1] = True
    false = torch.zeros(T, 1, dtype=torch.bool)
    td = TensorDict(
        {
            keys.ACTION: action, keys.DONE: false.clone(), keys.TERMINATED: false.clone(),
            keys.TRUNCATED: false.clone(), keys.SUCCESS: false.clone(), keys.EXPERT_PHASE: phase,
            keys.NEXT: {
                keys.REWARD: last.float(), keys.DONE: last.clone(), keys.TERMINATED: last.clone(),
                keys.TRUNCATED: false.clone(), keys.SUCCESS: last.clone(),
            },
        },
        batch_size=[T],
    )
    td.set(keys.STATE, state[:-1])
    td.set((keys.NEXT,) + keys.STATE, state[1:])
    td.set(keys.OBJECT_STATE, obj[:-1])
    td.set((keys.NEXT,) + keys.OBJECT_STATE, obj[1:])
    return td


def write_phased_demos(
    root: str | os.PathLike, num_episodes: int = 24, *, num_phases: int = 3, num_tasks: int = 2,
    min_duration: int = 8, max_duration: int = 14, seed: int = 0,
):
    """Write ``num_episodes`` phased episodes (task ``i % num_tasks``, named ``"task_<k>"``) and open the dataset.

    Durations are uniform in [min_duration, max_duration], speeds uniform in [0.3, 1.0], start positions
    uniform in [−0.5, 0.5]^6; everything is seeded by ``seed``.
    """
    from torchrl_skills.data import DemoDataset, DemoWriter

    g = torch.Generator().manual_seed(seed)
    names = [f"phase_{p}" for p in range(num_phases)]
    with DemoWriter(root, metadata={"env": "synthetic-phased", "expert_phases": names}) as writer:
        for i in range(num_episodes):
            dur = torch.randint(min_duration, max_duration + 1, (num_phases,), generator=g).tolist()
            speed = float(0.3 + 0.7 * torch.rand((), generator=g))
            start = (torch.rand(6, generator=g) - 0.5).tolist()
            k = i % num_tasks
            writer.add_episode(make_phased_episode(dur, speed, task=k, num_tasks=num_tasks, start=start),
                               task=f"task_{k}", language=f"do task {k}")
    return DemoDataset.open(root)
