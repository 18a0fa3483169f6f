"""Closed-loop evaluation of any TorchRL policy in any TorchRL env: success per episode, lengths, frames.

An episode is a success when the env's ``success`` entry is ``True`` at any step up to (and including) the
step where it is first done. Batched envs (``env.batch_size == [B]``, e.g. ``ParallelEnv`` or a vectorised env)
run ``B`` episodes per call to :meth:`~torchrl.envs.EnvBase.rollout`, which stops once all of them are done.

Recurrent policies (the skill actor, the BC LSTM) need their env to carry ``InitTracker()`` and the policy's
``make_tensordict_primer()`` transforms, exactly as for any TorchRL recurrent policy; this module only rolls out.

**Faults stay in their episode.** An exception raised by the policy (``policy_error``) or the simulator
(``sim_error``), a NaN / inf action (``nan_action``, caught before it reaches the simulator) or observation
(``nan_observation``) ends that episode as a failure with its reason in :attr:`RolloutResult.failure`; the
episodes already finished are kept and the evaluation goes on (with a fresh env from ``make_env`` after a
simulator error, when given). ``max_consecutive_faults`` faults in a row abort it with
:class:`EvaluationAborted`, which carries the partial result. The next episode starts from a reset, so a recurrent
policy's state is not carried over.

Frames can be kept for videos: pass ``record_key`` (``"pixels"``, ``keys.IMAGE``, ...) and write them with
:func:`write_gif` or :func:`write_png_strip` (imageio; mp4 needs FFmpeg libraries this machine lacks).

Examples:
    >>> import torch
    >>> from torchrl.envs import ToyVLAEnv
    >>> env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2)
    >>> def oracle(td):  # reads the target action back from the state
    ...     td["action"] = td["observation", "state"][..., 2:4]
    ...     return td
    >>> result = rollout_episodes(env, oracle, 3, max_steps=10, seed=0)
    >>> result.success.tolist(), result.length.tolist()
    ([True, True, True], [2, 2, 2])
    >>> result.success_rate
    1.0
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from torchrl_skills import keys

__all__ = ["RolloutResult", "EvaluationAborted", "PolicyOutputError", "FAULT_REASONS", "rollout_episodes", "frames_to_uint8_hwc",
           "write_gif", "write_png_strip"]

log = logging.getLogger(__name__)


@dataclass
class RolloutResult:
    """Per-episode outcomes of :func:`rollout_episodes`."""

    #: bool [N]: success anywhere in the episode.
    success: torch.Tensor
    #: int64 [N]: steps until the first done (or ``max_steps``).
    length: torch.Tensor
    #: One uint8 [T, H, W, C] array per episode when ``record_key`` was given, else empty.
    frames: list = field(default_factory=list)
    #: The raw rollout tensordicts, one per episode, when ``keep_data=True``.
    data: list = field(default_factory=list)
    #: Per episode: ``None`` when it ran to its end, else the fault that ended it (one of :data:`FAULT_REASONS`).
    failure: list = field(default_factory=list)
    #: Per episode: the fault's message (``""`` when none).
    failure_message: list = field(default_factory=list)
    #: Per episode: the seed it started from when ``episode_seeds`` was given, else empty.
    seeds: list = field(default_factory=list)
    #: float64 [N]: the sum of the episode's rewards (0 for an env without rewards; a faulty episode: NaN).
    returns: torch.Tensor | None = None

    @property
    def faults(self) -> dict:
        """``{reason: count}`` of the episodes a fault ended."""
        out: dict = {}
        for r in self.failure:
            if r is not None:
                out[r] = out.get(r, 0) + 1
        return out

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes."""
        return float(self.success.float().mean()) if self.success.numel() else math.nan

    @property
    def mean_length(self) -> float:
        """Mean episode length in steps."""
        return float(self.length.float().mean()) if self.length.numel() else math.nan

    def as_dict(self) -> dict:
        """``{"success_rate", "mean_length", "num_episodes", "faults"}``."""
        return {"success_rate": self.success_rate, "mean_length": self.mean_length,
                "num_episodes": int(self.success.numel()), "faults": self.faults}


#: Why a fault ended an episode.
FAULT_REASONS = ("policy_error", "sim_error", "nan_action", "nan_observation")


class EvaluationAborted(RuntimeError):
    """Too many faults in a row; ``.result`` holds the episodes run so far (faults included)."""

    def __init__(self, message: str, result: "RolloutResult"):
        super().__init__(message)
        self.result = result


class _EpisodeFault(Exception):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _nonfinite_leaf(td: TensorDictBase):
    for key, value in td.items(include_nested=True, leaves_only=True):
        if isinstance(key, tuple) and key[0] == "next":
            continue
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not torch.isfinite(value).all():
            return key
    return None


class PolicyOutputError(ValueError):
    """The policy's output cannot be an action for this env (no action entry, or the wrong shape): a bug of the
    policy, which stops the evaluation with one error instead of failing every episode as a fault."""


class _GuardedPolicy(torch.nn.Module):
    """Calls the policy, turning its faults and non-finite inputs / actions into :class:`_EpisodeFault`; an output
    that is not an action for the env (:class:`PolicyOutputError`) is raised as is.

    A module, so that ``env.rollout`` still finds the policy's parameters (and device) through it.
    """

    def __init__(self, policy, action_key=keys.ACTION, action_shape=None):
        super().__init__()
        self.policy, self.action_key, self.steps = policy, action_key, 0
        self.action_shape = tuple(action_shape) if action_shape is not None else None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        bad = _nonfinite_leaf(td)
        if bad is not None:
            raise _EpisodeFault("nan_observation", f"non-finite {bad!r} at step {self.steps}")
        try:
            out = self.policy(td)
        except Exception as err:  # noqa: BLE001 - any policy failure ends only its episode
            raise _EpisodeFault("policy_error", f"{type(err).__name__}: {err}") from err
        action = out.get(self.action_key, None) if isinstance(out, TensorDictBase) else None
        if not isinstance(action, torch.Tensor):
            found = sorted(map(str, out.keys(True, True)))[:12] if isinstance(out, TensorDictBase) else type(out).__name__
            raise PolicyOutputError(
                f"the policy wrote no {self.action_key!r} entry (its output holds: {found}); a policy must set the "
                "env's action key (e.g. TensorDictModule(..., out_keys=['action']))")
        if self.action_shape is not None and tuple(action.shape) != self.action_shape:
            raise PolicyOutputError(f"the policy's action has shape {list(action.shape)}, the env takes "
                                    f"{list(self.action_shape)} (its action_spec); fix the policy's output size")
        if action.is_floating_point() and not torch.isfinite(action).all():
            raise _EpisodeFault("nan_action", f"non-finite action at step {self.steps} (not sent to the simulator)")
        self.steps += 1
        return out


def _flag(td: TensorDictBase, key, shape) -> torch.Tensor:
    """``("next", key)`` (or the root entry) as a bool tensor of ``shape`` (batch + time), False if absent."""
    for k in (("next",) + (key if isinstance(key, tuple) else (key,)), key):
        value = td.get(k, None)
        if value is not None:
            value = value.bool()
            while value.ndim > len(shape):
                value = value.any(-1)
            return value
    return torch.zeros(shape, dtype=torch.bool)


def _lean_step_mdp(env):
    """``env._step_mdp`` (torchrl's key-aware ``step_mdp``: the same keys move from ``"next"`` to the root), built from
    the entries' dicts with no TensorDict calls in the plain case; torchrl's own ``_step_mdp`` otherwise.

    The plain case: an unbatched root ``TensorDict`` and ``"next"`` without names, whose excluded entries are leaves
    and whose sub-tensordicts are flat (``"observation"``). The result holds what torchrl's gives, in the same order:
    the root's entries less the excluded ones, each taking its ``"next"`` value where ``keys_from_next`` names it (a
    sub-tree: the root sub-tensordict's leaves, then the next ones over them, in a new sub-tensordict), then the new
    keys of ``"next"``. Non-tensor leaves (the instruction ``NonTensorData`` of every step) are shared, not cloned.
    Lazy stacks, ``keep_other=False``, names, batches and nested entries take torchrl's path."""
    from tensordict.base import is_tensor_collection

    from torchrl_skills.envs._common import _unchecked_td

    mdp = env._step_mdp
    if not getattr(mdp, "keep_other", False) or not hasattr(mdp, "keys_from_next"):
        return mdp
    exclude, from_next = mdp.exclude_from_root, mdp.keys_from_next
    nested = any(sub is not None and any(v is not None for v in sub.values()) for sub in from_next.values())
    if nested or any(sub is not None for sub in exclude.values()):
        return mdp  # a nested sub-tree, or an excluded one: torchrl's path
    # keys_from_next as (key, None for a leaf / the leaf names of a flat sub-tree)
    flat_tree = [(key, None if sub is None else tuple(sub)) for key, sub in from_next.items()]

    tensor = torch.Tensor

    def _plain(value) -> bool:  # an unbatched TensorDict without names whose entries are all leaves
        if type(value) is not TensorDict or value._td_dim_names is not None or value.batch_size:
            return False
        for v in value._tensordict.values():
            if type(v) is not tensor and is_tensor_collection(v):
                return False
        return True

    def flat_step(td, nxt):
        """The plain case's result (see above); None when a value breaks it (then torchrl's path runs)."""
        src, nd = td._tensordict, nxt._tensordict
        out = {}
        for key, value in src.items():
            if key in exclude:
                continue
            if key in from_next and key in nd:
                sub = from_next[key]
                if sub is None:
                    value = nd[key]  # a leaf, or a collection replaced whole (the instruction): shared
                else:
                    nsub = nd[key]
                    if not (_plain(value) and _plain(nsub)):
                        return None
                    entries, nsrc = dict(value._tensordict), nsub._tensordict
                    for leaf in sub:
                        if leaf in nsrc:
                            entries[leaf] = nsrc[leaf]
                    value = _unchecked_td(entries, value._device)
            elif is_tensor_collection(value):
                if not _plain(value):
                    return None
                value = _unchecked_td(dict(value._tensordict), value._device)  # what value.copy() builds
            out[key] = value
        for key, sub in flat_tree:
            if key not in out and key in nd:
                value = nd[key]
                if sub is not None:
                    if not _plain(value):
                        return None
                    nsrc = value._tensordict
                    value = _unchecked_td({leaf: nsrc[leaf] for leaf in sub if leaf in nsrc}, value._device)
                out[key] = value
        return _unchecked_td(out, td._device)

    def step(td):
        nxt = td._get_str("next", None)
        if (type(td) is TensorDict and type(nxt) is TensorDict and td._td_dim_names is None
                and nxt._td_dim_names is None and not td.batch_size and not nxt.batch_size):
            out = flat_step(td, nxt)
            if out is not None:
                return out
        return mdp(td)

    step.flat_step = flat_step  # for the tests: the dict-level path
    return step


def _any_true(flag: torch.Tensor) -> bool:
    """``bool(flag.any())``, read through numpy for a CPU tensor: the env's step already ran that torch code
    (``.numpy()`` of the action), while a reduction kernel between two physics steps costs the next step about
    5 % of MetaWorld's 0.75 ms (``benchmarks/bench_metaworld_env.py``)."""
    try:
        return bool(flag.numpy().any())
    except (RuntimeError, TypeError):
        return bool(flag.any())


def _direct_step(env):
    """``env._step`` when :meth:`EnvBase.step <torchrl.envs.EnvBase.step>` adds nothing to it, else ``None``.

    That is the case for an unbatched wrapper of this package (:class:`~torchrl_skills.envs._common.FastStepMixin`:
    its ``_step`` writes the reward and all three done flags itself, so ``_step_proc_data`` is a no-op) with
    ``run_type_checks`` off, fed a plain root ``TensorDict`` with no ``"next"`` preset and no ``"_step"`` mask
    (what :func:`_step_loop` checks per step). ``EnvBase.step`` then only asserts the batch size and runs
    ``td.set("next", env._step(td))``: :func:`_step_loop` does that set itself (about 10 us a step less, and the
    kept entries are read from the output directly). A ``TransformedEnv`` or any other env keeps ``env.step``.
    """
    from torchrl_skills.envs._common import FastStepMixin

    if not isinstance(env, FastStepMixin) or env.run_type_checks or tuple(env.batch_size):
        return None
    return env._step


def _keep_plan(keep: Sequence) -> list:
    """``(key, key inside "next" or None)`` per kept entry, in order: the entries under ``"next"`` are read from the
    step's output directly, the others from the root."""
    return [(k, (k[1] if len(k) == 2 else k[1:]) if isinstance(k, tuple) and len(k) > 1 and k[0] == "next" else None)
            for k in keep]


def _entry(td: TensorDictBase, key):
    """``td.get(key, None)``, read from a plain TensorDict's own dict when ``key`` is a string naming a tensor."""
    if type(key) is str and type(td) is TensorDict:
        value = td._tensordict.get(key)
        if type(value) is torch.Tensor:
            return value
    return td.get(key, None)


def _step_loop(env, policy, max_steps: int, td: TensorDictBase | None = None, keep: Sequence | None = None) -> TensorDictBase:
    """One episode of an unbatched env, as ``env.rollout(max_steps, policy, break_when_any_done=True)`` runs it
    (reset, then policy / step / step_mdp until done or ``max_steps``), without its per-step generic machinery.

    ``td``: start from this reset output instead of resetting (benchmarks time the steps only). ``keep``: the
    entries to keep per step (e.g. ``("next", "done")``); the episode's ``[T]`` tensordict then holds only those
    (the ones present), which saves a copy of every step and the stack of whole steps. ``None`` keeps everything.
    The wrappers of this package are stepped through ``env._step`` directly (:func:`_direct_step`).
    """
    from torchrl.envs.utils import step_mdp

    mdp = _lean_step_mdp(env) if hasattr(env, "_step_mdp") else (lambda t: step_mdp(t, keep_other=True))
    direct = _direct_step(env)
    plan = _keep_plan(keep) if keep is not None else []
    td = env.reset() if td is None else td
    steps = []
    for i in range(max_steps):
        td = policy(td) if policy is not None else env.rand_action(td)
        if direct is not None and type(td) is TensorDict and not td.batch_size and "next" not in td._tensordict \
                and "_step" not in td._tensordict:
            out = direct(td)
            td.set("next", out)
        else:
            td = env.step(td)
            out = td.get("next")
        nxt = mdp(td)
        if keep is None:
            steps.append(td.copy())
        else:
            steps.append({k: v for k, inner in plan
                          if (v := (_entry(td, k) if inner is None else _entry(out, inner))) is not None})
        if i == max_steps - 1:
            break
        done = _entry(nxt, keys.DONE)
        if done is not None:  # torchrl sets done = terminated | truncated
            if _any_true(done):
                break
        elif any(_any_true(v) for k in (keys.TERMINATED, keys.TRUNCATED) if (v := nxt.get(k, None)) is not None):
            break
        td = nxt
    if keep is None:
        return torch.stack(steps, 0)
    return TensorDict({k: torch.stack([s[k] for s in steps], 0) for k in steps[0]}, batch_size=[len(steps)])


def rollout_episodes(
    env,
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    num_episodes: int,
    *,
    max_steps: int = 1000,
    seed: int | None = None,
    record_key=None,
    deterministic: bool = True,
    success_key=keys.SUCCESS,
    keep_data: bool = False,
    progress_bar: bool = False,
    make_env: Callable[[], object] | None = None,
    max_consecutive_faults: int = 5,
    loop: str = "step",
    episode_seeds: Sequence[int] | None = None,
) -> RolloutResult:
    """Run ``num_episodes`` closed-loop episodes of ``policy`` in ``env``.

    Args:
        env: a TorchRL env, unbatched or with a 1-d batch (several episodes per call).
        policy: a callable/TensorDictModule writing ``action``; ``None`` takes random actions.
        num_episodes: how many episodes to run (a batched env runs ``ceil(N / B)`` rounds and keeps the first N).

    Keyword Args:
        max_steps: step limit per episode (the env's own truncation also ends it).
        seed: seeds the env once before the first episode (``env.set_seed``); ``None`` leaves it as is.
        record_key: an image entry to keep per episode (uint8 CHW/HWC or float [0, 1]), e.g. ``"pixels"``.
        deterministic: act with ``InteractionType.DETERMINISTIC`` (mode/mean) instead of sampling.
        success_key: the success flag; an env without it only ever reports failures.
        keep_data: also keep each episode's tensordict (trimmed at its first done).
        progress_bar: show a progress bar over rounds.
        make_env: builds a fresh env after a simulator error (the broken one is not used again; the ones built here
            are closed at the end). ``None``: keep the env (its next reset may recover it).
        max_consecutive_faults: abort after this many faulty rounds in a row.
        loop: ``"step"`` (unbatched envs: a plain ``env.step`` + ``step_mdp`` loop, ``env._step`` for the wrappers
            of this package, the same episodes as ``env.rollout`` at about half of TorchRL's per-step cost;
            ``benchmarks/bench_metaworld_env.py``) or
            ``"rollout"`` (``env.rollout``; batched envs always use it).
        episode_seeds: one seed per episode (unbatched envs): before episode i, ``env.set_seed(episode_seeds[i])``
            and ``torch.manual_seed(episode_seeds[i])``, so an episode depends on its seed only, not on the episodes
            before it (what :mod:`torchrl_skills.evaluation.distributed` shards on). Overrides ``seed``. The
            caller's torch RNG state is restored afterwards.

    Returns:
        :class:`RolloutResult` (a faulty episode: failure, length = the steps it ran, no frames / data: ``None``).

    Raises:
        ValueError: ``num_episodes`` or ``max_steps`` < 1, or an env with more than one batch dimension.
        EvaluationAborted: ``max_consecutive_faults`` faults in a row; ``.result`` has the episodes so far.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if loop not in ("step", "rollout"):
        raise ValueError(f"loop must be 'step' or 'rollout', got {loop!r}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    batch = tuple(env.batch_size)
    if len(batch) > 1:
        raise ValueError(f"rollout_episodes supports envs with at most one batch dim, got batch_size={list(batch)}")
    width = batch[0] if batch else 1
    rounds = math.ceil(num_episodes / width)
    if episode_seeds is not None:
        episode_seeds = [int(s) for s in episode_seeds]
        if batch:
            raise ValueError(f"episode_seeds needs an unbatched env (one episode per seed), got batch_size={list(batch)}")
        if len(episode_seeds) != num_episodes:
            raise ValueError(f"episode_seeds has {len(episode_seeds)} seeds for num_episodes={num_episodes}")
    elif seed is not None:
        env.set_seed(seed)
    was_training = getattr(policy, "training", None)
    if isinstance(policy, torch.nn.Module):
        policy.eval()
    successes, lengths, frames, data, failure, messages, returns = [], [], [], [], [], [], []
    interaction = InteractionType.DETERMINISTIC if deterministic else InteractionType.RANDOM
    from torchrl_skills.utils.run import progress

    def result() -> RolloutResult:
        n = num_episodes
        return RolloutResult(success=torch.tensor(successes[:n], dtype=torch.bool),
                             length=torch.tensor(lengths[:n], dtype=torch.int64), frames=frames[:n], data=data[:n],
                             failure=failure[:n], failure_message=messages[:n],
                             seeds=list(episode_seeds[:len(successes[:n])]) if episode_seeds is not None else [],
                             returns=torch.tensor(returns[:n], dtype=torch.float64))

    built, consecutive = [], 0
    try:
        action_shape = tuple(env.action_spec.shape)
    except (AttributeError, KeyError, NotImplementedError):
        action_shape = None
    guard = _GuardedPolicy(policy, action_shape=action_shape) if policy is not None else None
    caller_rng = torch.get_rng_state() if episode_seeds is not None else None
    try:
        with torch.no_grad(), set_interaction_type(interaction):
            for r in progress(range(rounds), desc="rollouts", disable=None if progress_bar else True):
                if guard is not None:
                    guard.steps = 0
                if episode_seeds is not None:
                    env.set_seed(episode_seeds[r])
                    torch.manual_seed(episode_seeds[r])
                try:
                    if loop == "step" and not batch:
                        keep = None if keep_data else [
                            k for k in (("next", keys.DONE), ("next", keys.REWARD), keys.DONE,
                                        ("next",) + (success_key if isinstance(success_key, tuple) else (success_key,)),
                                        success_key, record_key) if k is not None]
                        td = _step_loop(env, guard, max_steps, keep=keep)
                    else:
                        td = env.rollout(
                            max_steps,
                            guard,
                            break_when_any_done=not batch,
                            break_when_all_done=bool(batch),
                            auto_cast_to_device=True,
                        )
                except PolicyOutputError:  # a policy bug, not a fault of one episode: one error for the run
                    raise
                except Exception as err:  # noqa: BLE001 - a fault ends this round's episodes only
                    reason = err.reason if isinstance(err, _EpisodeFault) else "sim_error"
                    message = str(err) if isinstance(err, _EpisodeFault) else f"{type(err).__name__}: {err}"
                    steps = guard.steps if guard is not None else 0
                    for _b in range(width):
                        successes.append(False)
                        lengths.append(steps)
                        returns.append(math.nan)
                        failure.append(reason)
                        messages.append(message)
                        if record_key is not None:
                            frames.append(None)
                        if keep_data:
                            data.append(None)
                    consecutive += 1
                    log.warning("rollout round %d: %s (%s); the episode counts as a failure", r, reason, message)
                    if consecutive >= max_consecutive_faults:
                        raise EvaluationAborted(
                            f"evaluation aborted after {consecutive} faulty rounds in a row ({len(successes)} episodes "
                            f"run; faults {result().faults}); last: {reason}: {message}", result()) from err
                    if reason == "sim_error" and make_env is not None:
                        env = make_env()
                        built.append(env)
                        if seed is not None and episode_seeds is None:
                            env.set_seed(seed + 7919 * len(built))
                    continue
                consecutive = 0
                if not batch:
                    td = td.unsqueeze(0)
                shape = td.shape  # [B, T]
                done = _flag(td, keys.DONE, shape)
                success = _flag(td, success_key, shape)
                reward = td.get(("next", keys.REWARD), None)
                for b in range(shape[0]):
                    hits = done[b].nonzero()
                    length = int(hits[0]) + 1 if hits.numel() else shape[1]
                    successes.append(bool(success[b, :length].any()))
                    lengths.append(length)
                    returns.append(float(reward[b, :length].double().sum()) if reward is not None else 0.0)
                    if record_key is not None:
                        frames.append(frames_to_uint8_hwc(td[b, :length].get(record_key)))
                    if keep_data:
                        data.append(td[b, :length].clone())
                    failure.append(None)
                    messages.append("")
    finally:
        if caller_rng is not None:
            torch.set_rng_state(caller_rng)
        if isinstance(policy, torch.nn.Module) and was_training:
            policy.train()
        for e in built:
            try:
                e.close()
            except Exception:  # noqa: BLE001 - a broken env may not close cleanly
                pass
    out = result()
    if out.faults:
        log.warning("evaluation: %d of %d episodes ended by a fault: %s", sum(out.faults.values()), num_episodes,
                    out.faults)
    return out


def frames_to_uint8_hwc(frames) -> np.ndarray:
    """[T, C, H, W] or [T, H, W, C] frames (uint8, or float in [0, 1]) → uint8 numpy [T, H, W, C].

    Examples:
        >>> frames_to_uint8_hwc(torch.zeros(5, 3, 8, 6)).shape
        (5, 8, 6, 3)
        >>> frames_to_uint8_hwc(torch.ones(5, 8, 6, 3)).dtype
        dtype('uint8')
    """
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if arr.ndim != 4:
        raise ValueError(f"frames must be [T, C, H, W] or [T, H, W, C], got shape {arr.shape}")
    if arr.shape[1] in (1, 3) and arr.shape[-1] not in (1, 3):
        arr = arr.transpose(0, 2, 3, 1)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr.astype(np.float32), 0.0, 1.0) * 255).round().astype(np.uint8)
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return np.ascontiguousarray(arr)


def _atomic_write(path, write):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    write(tmp)
    os.replace(tmp, path)
    return path


def write_gif(frames, path: str | os.PathLike, *, fps: int = 10) -> Path:
    """Write frames ([T, C, H, W] or [T, H, W, C]) as an animated GIF with imageio (atomically)."""
    import imageio.v2 as imageio

    arr = frames_to_uint8_hwc(frames)
    return _atomic_write(path, lambda p: imageio.mimsave(p, list(arr), duration=1.0 / fps, loop=0))


def write_png_strip(frames, path: str | os.PathLike, *, num: int = 8, indices: Sequence[int] | None = None) -> Path:
    """Write ``num`` evenly spaced frames (or those at ``indices``) side by side as one PNG (atomically)."""
    import imageio.v2 as imageio

    arr = frames_to_uint8_hwc(frames)
    if indices is None:
        indices = np.linspace(0, len(arr) - 1, num=min(num, len(arr))).round().astype(int)
    strip = np.concatenate([arr[i] for i in indices], axis=1)
    return _atomic_write(path, lambda p: imageio.imwrite(p, strip, format="png"))
