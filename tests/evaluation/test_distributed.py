"""Sharded evaluation (issue 12): 2 local workers and a local Ray cluster give exactly the serial results, episode for
episode, and a worker that dies mid-evaluation loses only the episodes in flight, which are rerun."""
from __future__ import annotations

import os
from functools import partial

import pytest
import torch
from torch import nn

from torchrl_skills import keys
from torchrl_skills.evaluation.distributed import ShardedEvaluator, episode_seeds, ignore_policy, merge_shards, shard_indices
from torchrl_skills.evaluation.rollout import rollout_episodes


class NoisyTracker(nn.Module):
    """Reads ToyVLAEnv's target action out of the state and adds torch noise: succeeds in some episodes only, and
    which ones depends on the torch RNG (so the per-episode torch seed is tested too)."""

    def __init__(self, noise: float = 0.15, die_at: int | None = None, marker: str = ""):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))
        self.noise, self.die_at, self.marker = noise, die_at, marker

    def forward(self, td):
        target = td["observation", "state"][..., 2:4]
        if self.die_at is not None and td["observation", "state"].abs().sum() > 0 and not os.path.exists(self.marker):
            # the first worker to run the episode with this many steps gone dies (once, across processes)
            if int(td.get("step_count", torch.zeros(1)).max()) >= self.die_at:
                open(self.marker, "w").close()
                os._exit(3)
        td[keys.ACTION] = self.scale * target + self.noise * torch.randn_like(target)
        return td


def _toy_env(policy=None):
    from torchrl.envs import StepCounter, ToyVLAEnv, TransformedEnv

    return TransformedEnv(ToyVLAEnv(action_dim=2, state_dim=4, success_steps=3, success_tol=0.2), StepCounter())


def _lift_env(policy=None):
    from torchrl_skills.envs.registry import make_env

    return make_env("robosuite/Lift", cameras=(), seed=0, horizon=12, env_kwargs={"reward_shaping": True})


class StateMLP(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(9, 16), nn.Tanh(), nn.Linear(16, 7))

    def forward(self, td):
        a = torch.tanh(self.net(td["observation", "state"]))
        td[keys.ACTION] = a + 0.3 * torch.randn_like(a)  # stochastic: the torch seed matters
        return td


def _records(res):
    return list(zip(res.success.tolist(), res.length.tolist(), res.seeds, [round(r, 9) for r in res.returns.tolist()]))


def test_shards_cover_every_index_once():
    shards = shard_indices(21, 2)
    assert sorted(i for s in shards for i in s) == list(range(21)) and len(shards) == 7
    with pytest.raises(RuntimeError, match="expected 0..2"):
        merge_shards([{"episodes": [{"index": 0}, {"index": 2}]}], 3)


def test_episode_results_do_not_depend_on_the_episodes_before():
    """The property sharding rests on: episode i from its own seed gives the same outcome in any order."""
    env, policy = _toy_env(), NoisyTracker()
    seeds = episode_seeds(7, range(8))
    full = rollout_episodes(env, policy, 8, max_steps=8, episode_seeds=seeds)
    tail = rollout_episodes(env, policy, 3, max_steps=8, episode_seeds=seeds[5:])
    assert _records(full)[5:] == _records(tail)
    assert 0 < full.success.sum() < 8, "the check needs both outcomes"
    # without per-episode seeds the same episodes differ (the env's state carries over): the check can fail
    chained = rollout_episodes(env, policy, 8, max_steps=8, seed=7)
    assert chained.success.tolist() != full.success.tolist() or chained.length.tolist() != full.length.tolist()


def test_torch_rng_of_the_caller_is_restored():
    env, policy = _toy_env(), NoisyTracker()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    rollout_episodes(env, policy, 2, max_steps=4, episode_seeds=[1, 2])
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_two_workers_equal_serial_on_robosuite(backend):
    pytest.importorskip("ray") if backend == "ray" else None
    policy = StateMLP()
    serial = ShardedEvaluator(_lift_env, workers=1).evaluate(policy, 6, seed=3, max_steps=12, deterministic=False)
    ev = ShardedEvaluator(_lift_env, workers=2, backend=backend)
    sharded = ev.evaluate(policy, 6, seed=3, max_steps=12, deterministic=False)
    assert _records(sharded) == _records(serial)
    assert len(set(serial.returns.tolist())) > 1, "episodes must differ for the check to mean anything"
    assert len(ev.last_workers) == 2, f"both workers must run episodes: {ev.last_workers}"
    if backend == "ray":
        import ray

        ray.shutdown()


def test_two_workers_equal_serial_with_successes_and_failures():
    policy = NoisyTracker()
    make = partial(ignore_policy, _toy_env)
    serial = ShardedEvaluator(make).evaluate(policy, 12, seed=5, max_steps=8, deterministic=False)
    sharded = ShardedEvaluator(make, workers=2).evaluate(policy, 12, seed=5, max_steps=8, deterministic=False)
    assert _records(sharded) == _records(serial)
    assert 0 < int(serial.success.sum()) < 12


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_a_dead_worker_loses_only_its_episodes(tmp_path, backend):
    if backend == "ray":
        pytest.importorskip("ray")
    marker = str(tmp_path / f"died-{backend}")
    serial = ShardedEvaluator(_toy_env).evaluate(NoisyTracker(), 12, seed=5, max_steps=8, deterministic=False)
    dying = NoisyTracker(die_at=2, marker=marker)
    ev = ShardedEvaluator(_toy_env, workers=2, backend=backend, per_worker=3)
    res = ev.evaluate(dying, 12, seed=5, max_steps=8, deterministic=False)
    assert os.path.exists(marker), "a worker must have died"
    assert _records(res) == _records(serial)
    assert res.faults == {}
    if backend == "ray":
        import ray

        ray.shutdown()


def test_finetune_skills_with_two_eval_workers_equals_one(tmp_path, monkeypatch, capsys):
    """The recipes' evaluation with eval.workers=2 runs (the actor and the env factory pickle, the skill records come
    back) and reports what one worker does. A wiring test: at smoke scale the summary does not depend on the
    initial states, so the episode-for-episode equality is the tests above."""
    import json

    from torchrl_skills.recipes.cli import main as cli_main

    monkeypatch.chdir(tmp_path)
    assert cli_main(["collect-demos", "--preset", "smoke", "logger=none"]) == 0
    assert cli_main(["pretrain-skills", "--preset", "smoke", "log.backend=none"]) == 0
    out = {}
    for workers in (1, 2):
        capsys.readouterr()
        assert cli_main(["finetune-skills", "--preset", "smoke", "log.backend=none", f"eval.workers={workers}",
                         "eval.num_rollouts=4", f"log.run_dir=runs/ft{workers}"]) == 0
        out[workers] = json.loads(capsys.readouterr().out)
    for key in ("success_by_epoch", "rollout_segments"):
        assert out[1][key] == out[2][key], key
    assert out[1]["rollout_segments"]["mean_episode_length"] > 0


def test_study_evaluate_policy_same_on_an_env_and_on_two_workers():
    """The shift study's evaluate_policy: per-episode seeding on its env equals a 2-worker ShardedEvaluator, and the
    old chained seeding is refused on workers (it cannot be sharded)."""
    from torchrl_skills.studies.bc import evaluate_policy

    policy = NoisyTracker()
    one = evaluate_policy(policy, _toy_env(), episodes=10, max_steps=8, seed=4)
    ev = ShardedEvaluator(_toy_env, workers=2)
    two = evaluate_policy(policy, ev, episodes=10, max_steps=8, seed=4)
    assert one["successes"] == two["successes"] and 0 < sum(one["successes"]) < 10
    with pytest.raises(ValueError, match="seeds every episode by its index"):
        evaluate_policy(policy, ev, episodes=2, max_steps=8, seed=4, seeding="chained")


def test_offset_seeding_gives_episode_i_the_seed_s_plus_i_on_any_split():
    """seeding='offset' (LIBERO's protocol: set_seed(s) starts from init state s mod 50): seeds s + i, sharded = serial."""
    policy = NoisyTracker()
    serial = ShardedEvaluator(_toy_env).evaluate(policy, 6, seed=0, max_steps=8, deterministic=False, seeding="offset")
    sharded = ShardedEvaluator(_toy_env, workers=2).evaluate(policy, 6, seed=0, max_steps=8, deterministic=False,
                                                             seeding="offset")
    assert serial.seeds == list(range(6)) and _records(sharded) == _records(serial)
    with pytest.raises(ValueError, match="seeding must be one of"):
        ShardedEvaluator(_toy_env, workers=2).evaluate(policy, 2, seed=0, max_steps=8, seeding="index")
