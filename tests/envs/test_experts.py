"""Scripted experts: success on Lift, noise statistics, variations, reset detection, errors, MetaWorld wrapper."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from torchrl_skills import keys
from torchrl_skills.envs.collect import collect_episodes, rollout_episode
from torchrl_skills.envs.experts import (
    EXPERT_PHASE,
    OPERATOR_STYLES,
    PHASE_NAMES,
    TASK_ENVS,
    ExpertVariation,
    RobosuiteExpert,
    episode_seed,
    make_expert,
    resolve_variation,
    sample_variation,
    supported_tasks,
)
from torchrl_skills.envs.robosuite import RobosuiteEnv


@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", cameras=(), seed=0)
    yield env
    env.close()


def test_lift_expert_succeeds(lift):
    expert = make_expert(lift, seed=0)
    assert isinstance(expert, RobosuiteExpert)
    res = collect_episodes(lift, expert, 5, seed=(0, 0))
    assert res.attempts == 5
    assert res.successes >= 4, res.summary()
    ep = res.episodes[0]
    assert ep[keys.ACTION].shape[-1] == 7 and ep[keys.ACTION].dtype == torch.float32
    assert bool(ep[keys.ACTION].abs().max() <= 1)
    # stopped at the first success, which is flagged terminated/done
    assert bool(ep["next", keys.SUCCESS][-1]) and bool(ep["next", keys.DONE][-1]) and bool(ep["next", keys.TERMINATED][-1])
    assert not bool(ep["next", keys.SUCCESS][:-1].any())


def test_same_seed_same_episode(lift):
    expert = make_expert(lift, variation="diverse", noise=0.1, seed=3)
    a = rollout_episode(lift, expert, seed=11, max_steps=30)
    b = rollout_episode(lift, expert, seed=11, max_steps=30)
    c = rollout_episode(lift, expert, seed=12, max_steps=30)
    torch.testing.assert_close(a[keys.ACTION], b[keys.ACTION])
    assert a[keys.ACTION].shape != c[keys.ACTION].shape or not torch.allclose(a[keys.ACTION], c[keys.ACTION])


def test_noise_std_through_expert(lift):
    sigma = 0.05
    clean = make_expert(lift, seed=0)
    noisy = make_expert(lift, seed=0, noise=sigma)
    lift.set_seed(0)
    lift.reset()
    clean.reset(1)
    noisy.reset(1)
    raw = lift.raw_obs
    # the state machine does not move on while the obs stays the same, so the difference is the noise
    diffs, bases = [], []
    for _ in range(300):
        base = clean.act(raw)
        diffs.append(noisy.act(raw) - base)
        bases.append(base)
    diffs, bases = np.stack(diffs), np.stack(bases)
    inner = np.abs(bases) < 1 - 4 * sigma  # dims far from the clip bounds
    assert inner.sum() > 300
    assert abs(diffs[inner].std() - sigma) < 0.15 * sigma
    assert abs(diffs[inner].mean()) < 0.2 * sigma
    # large noise is clipped to the action bounds, through the TensorDict interface too
    wild = make_expert(lift, seed=0, noise=3.2)
    td = wild(lift.reset())
    assert bool(td[keys.ACTION].abs().max() <= 1)
    with pytest.raises(ValueError, match="noise must be a finite std >= 0"):
        make_expert(lift, noise=-0.1)


def test_resets_detected_without_explicit_reset(lift):
    expert = make_expert(lift, seed=0)
    first = lift.rollout(70, expert, break_when_any_done=False)
    assert bool(first["next", keys.SUCCESS].any())
    episodes = expert._episode
    # env.rollout resets the env; the expert notices the step counter going back and restarts
    second = lift.rollout(70, expert, break_when_any_done=False)
    assert expert._episode == episodes + 1
    assert bool(second["next", keys.SUCCESS].any())
    # with InitTracker, "is_init" marks the new episode
    tracked = TransformedEnv(lift, InitTracker())
    expert2 = make_expert(tracked, seed=0)
    expert2(tracked.reset())
    assert expert2._episode == 0
    td = tracked.reset()
    assert bool(td[keys.IS_INIT].all())
    expert2(td)
    assert expert2._episode == 1
    # an explicit reset(seed) before the first step is not applied twice (the seed's variation is kept)
    expert3 = make_expert(lift, variation="diverse", seed=0)
    expert3.reset(seed=5)
    v = expert3.variation
    expert3(tracked.reset())
    assert expert3.variation == v and expert3._episode == 0


def test_variations_deterministic_and_diverse():
    assert sample_variation(7) == sample_variation(7)
    assert sample_variation(np.random.default_rng(7)) == sample_variation(np.random.default_rng(7))
    draws = [sample_variation(s) for s in range(40)]
    assert len({d.style for d in draws}) >= 3  # several behaviour modes, not one
    assert len({d.gain for d in draws}) == 40
    for d in draws:
        ranges = OPERATOR_STYLES[d.style]
        assert ranges.gain[0] <= d.gain <= ranges.gain[1]
        assert ranges.approach_height[0] <= d.approach_height <= ranges.approach_height[1]
    assert resolve_variation("hasty", 3).style == "hasty"
    assert resolve_variation(None, 3) == ExpertVariation()
    with pytest.raises(ValueError, match="unknown variation"):
        resolve_variation("speedy", 0)
    with pytest.raises(ValueError, match="unknown operator style"):
        sample_variation(0, styles=["speedy"])
    with pytest.raises(ValueError, match="gain must be > 0"):
        ExpertVariation(gain=0)
    assert episode_seed(0, 1, 2) != episode_seed(0, 1, 3)


def test_expert_variation_changes_behaviour(lift):
    slow = make_expert(lift, variation=ExpertVariation(gain=4.0, max_speed=0.5), seed=0)
    fast = make_expert(lift, seed=0)
    a = rollout_episode(lift, slow, seed=2)
    b = rollout_episode(lift, fast, seed=2)
    assert bool(a["next", keys.SUCCESS][-1]) and bool(b["next", keys.SUCCESS][-1])
    assert a.batch_size[0] > b.batch_size[0]


def test_make_expert_errors():
    door = RobosuiteEnv("Door", cameras=(), object_state_layout="raw")
    try:
        with pytest.raises(ValueError, match="supported tasks.*robosuite/Lift"):
            make_expert(door)
    finally:
        door.close()
    with pytest.raises(TypeError, match="raw_obs"):
        make_expert(object())
    assert "robosuite/PickPlaceCan" in supported_tasks("robosuite")
    with pytest.raises(ValueError, match="unknown suite"):
        supported_tasks("libero")


@pytest.mark.parametrize("task", sorted(TASK_ENVS))
def test_variation_success_is_its_own(task):
    env = RobosuiteEnv(task, cameras=(), seed=0)
    try:
        assert type(env.base_env).__name__ == TASK_ENVS[task] and env.task_plan.success is not None
        expert = make_expert(env, seed=0)
        env.set_seed(1)
        expert.reset(1)
        assert not bool(env.reset()[keys.SUCCESS])
        ep = rollout_episode(env, expert, seed=1)
        assert bool(ep["next", keys.SUCCESS][-1]), (task, ep.batch_size)
        assert not bool(ep["next", keys.SUCCESS][:-1].any())
        if task == "StackGreenOnRed":  # robosuite's own check (red on green) disagrees: the variation's check is used
            assert not env.base_env._check_success()
    finally:
        env.close()


def test_phase_recorded_with_actions(lift):
    expert = make_expert(lift, seed=0, record_phase=True)
    assert expert.out_keys == [keys.ACTION, EXPERT_PHASE]
    ep = rollout_episode(lift, expert, seed=4)
    phase = ep[EXPERT_PHASE]
    assert phase.dtype == torch.int64 and phase.shape == ep.batch_size
    names = [PHASE_NAMES[i] for i in phase.unique_consecutive().tolist()]
    assert names[:4] == ["reach", "descend", "grasp", "lift"]
    assert EXPERT_PHASE not in rollout_episode(lift, make_expert(lift, seed=0), seed=4, max_steps=3).keys(True)
    custom = make_expert(lift, seed=0, record_phase=True).set_keys(phase=("labels", "phase"))
    assert custom(lift.reset())["labels", "phase"].item() == PHASE_NAMES.index("reach")


def test_set_keys_nested(lift):
    expert = make_expert(lift, seed=0).set_keys(action=("agent", "action"))
    td = expert(TensorDict({}, []))
    assert td["agent", "action"].shape == (7,)
    assert expert.out_keys == [("agent", "action")]
    with pytest.raises(ValueError, match="unknown key"):
        expert.set_keys(reward="r")


def test_metaworld_expert_with_goal():
    from torchrl_skills.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv("reach-v3", split="ML10-train", cameras=(), seed=0, goal_observable=False)
    try:
        expert = make_expert(env, seed=0)
        res = collect_episodes(env, expert, 2, seed=(0, 0), max_steps=200)
        assert res.successes == 2, res.summary()
        assert res.episodes[0][keys.ACTION].shape[-1] == 4
    finally:
        env.close()
