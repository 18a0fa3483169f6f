"""Paper B's shift datasets: a fixed target task plus pretraining videos at increasing magnitudes of one shift.

A :class:`ShiftSpec` holds, for one shift, the **target** (the env in which downstream demos are collected and
policies are evaluated) and one **source** per magnitude (the env and expert the pretraining videos come from).
Every source is a :class:`CollectionSpec`; the in-distribution source (``magnitudes[0]``) *is* the target, and
each shifted source differs from it only in the fields named in :attr:`ShiftSpec.factors` (tested in
``tests/envs/test_shift_datasets.py``). Videos of every magnitude use the same per-episode seeds, so object
placements and noise streams line up across magnitudes.

===============  =====================  ==================================================================
shift            suite / target         magnitudes (first = in-distribution)
===============  =====================  ==================================================================
``task``         MetaWorld ML10 test    ``in-dist`` (target task) · ``target+train`` (target task + the 10 ML10
                 task (drawer-open)     train tasks) · ``related`` (train tasks on the same object) ·
                                        ``ML10-train`` (the 10 train tasks: Paper B's "task-shift")
``camera``       MetaWorld, camera      ``in-dist`` (fixed target pose) · ``shift-1`` (yaw uniform in ±10° about
                 ``corner``             the target) · ``shift-2`` (range moved by 10°: [0°, 20°]) · ``shift-3``
                                        ([10°, 30°]); sampled per video (Fig. 5)
``color``        MetaWorld, drawer      ``in-dist`` · ``object`` (random colour of the task object per video:
                                        Paper B's Fig. 6) · ``object+table`` (also table and wall) · ``scene``
                                        (every geom, robot included)
``noise``        robosuite Lift, Panda  action-noise std ``0.05`` (in-dist) · ``0.8`` · ``1.6`` · ``2.4`` · ``3.2``
                                        (§4.4) · ``multi-op`` (σ 0.05 with a different scripted "operator" style
                                        per video: several behaviour modes, our stand-in for robomimic MH)
``morphology``   robosuite Lift, Panda  ``in-dist`` (Panda) · ``+others`` (Panda and the 5 others) ·
                                        ``held-out-5`` (Sawyer, IIWA, Jaco, Kinova3, UR5e: §4.5) ·
                                        ``held-out-1`` (UR5e only)
===============  =====================  ==================================================================

The paper has one shifted dataset for task and colour, three for camera and five noise levels; the extra
task / colour / morphology magnitudes above are ours (so every shift has at least three), ordered by how
much of the target the data still covers and how far the rest lies from it.

Datasets are written with :class:`~torchrl_skills.data.DemoWriter` under
``<root>/<suite>/<fingerprint>`` (the fingerprint hashes the :class:`CollectionSpec`, the episode count and the
seed), so two magnitudes or two shifts that need the same data share one copy, a complete dataset is reused
and a killed collection resumes after its last complete episode. Pretraining videos keep their actions
(stored, though the video objectives do not need them). A dataset that mixes robots (the morphology shift's
``+others`` and ``held-out-5``) leaves out the proprio state, whose size differs across robots
(:func:`robot_specific_entries`; the metadata lists the dropped entries).

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for
    Control?", §3 (dataset construction: 200 videos from a noise-injected closed-loop policy) and §4.

Examples:
    >>> spec = make_shift_spec("camera")
    >>> spec.magnitudes
    ('in-dist', 'shift-1', 'shift-2', 'shift-3')
    >>> spec.source("shift-2").camera_yaw, spec.target.camera_yaw
    ((0.0, 20.0), (0.0, 0.0))
    >>> spec.changed_fields("shift-2")
    ('camera_yaw',)
    >>> make_shift_spec("noise").source("1.6").noise
    1.6
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "SHIFTS",
    "CollectionSpec",
    "ShiftSpec",
    "make_shift_spec",
    "make_collection_env",
    "make_shift_dataset",
    "make_target_demos",
    "robot_specific_entries",
    "collect_dataset",
    "ML10_RELATED",
]

log = logging.getLogger(__name__)

#: The five shifts of Paper B, in its order.
SHIFTS = ("task", "camera", "color", "noise", "morphology")

#: ML10 train tasks that act on the same object (or the same motion) as each ML10 test task.
ML10_RELATED = {
    "drawer-open-v3": ("drawer-close-v3",),
    "door-close-v3": ("door-open-v3",),
    "shelf-place-v3": ("pick-place-v3",),
    "sweep-into-v3": ("sweep-v3", "push-v3"),
    "lever-pull-v3": ("door-open-v3", "window-open-v3"),
}

#: The ML10 train tasks (Paper B's task-shift pretraining data).
ML10_TRAIN = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "sweep-v3", "basketball-v3",
)
ML10_TEST = ("drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3")

#: Robots of the morphology shift (§4.5): pretrain on the five, evaluate on Panda.
MORPHOLOGY_ROBOTS = ("Sawyer", "IIWA", "Jaco", "Kinova3", "UR5e")
#: Action-noise std of the suboptimal-behaviour shift (§4.4); the first is the in-distribution one.
NOISE_LEVELS = (0.05, 0.8, 1.6, 2.4, 3.2)

#: A colour-shift body list meaning "every geom of the scene".
ALL_GEOMS = ("*",)

_SUITES = ("metaworld", "robosuite")


@dataclass(frozen=True)
class CollectionSpec:
    """How one set of episodes is collected: env(s), shift knobs and expert. Frozen, hashable, JSON-able.

    Episode ``i`` runs task ``tasks[i % len(tasks)]`` with robot ``robots[i % len(robots)]`` (robosuite).

    Args:
        suite: ``"metaworld"`` or ``"robosuite"``.
        tasks: env names (MetaWorld ``"drawer-open-v3"``, robosuite ``"Lift"``); episodes cycle through them.

    Keyword Args:
        robots: robosuite robots, cycled through per episode (``()`` for MetaWorld).
        camera: the camera rendered to ``("observation", "image")``.
        camera_yaw: (low, high) degrees of the camera orbit about the looked-at point, drawn per episode;
            (0, 0) is the target pose (no orbit applied).
        camera_pitch: (low, high) degrees, likewise.
        color_bodies: bodies whose colour is drawn at random per episode (``()``: none; :data:`ALL_GEOMS`: every geom).
        noise: std of the Gaussian action noise added to the expert (actions then clipped to [-1, 1]).
        variation: the expert's behaviour variation (``None``: the plain expert; ``"diverse"``: a random
            operator style per episode, see :mod:`torchrl_skills.envs.experts.variations`).
        image_size: square image size.
        horizon: episode step limit; episodes also end at success.
    """

    suite: str
    tasks: tuple[str, ...]
    robots: tuple[str, ...] = ()
    camera: str = "corner"
    camera_yaw: tuple[float, float] = (0.0, 0.0)
    camera_pitch: tuple[float, float] = (0.0, 0.0)
    color_bodies: tuple[str, ...] = ()
    noise: float = 0.0
    variation: str | None = None
    image_size: int = 64
    horizon: int = 100

    def __post_init__(self):
        if self.suite not in _SUITES:
            raise ValueError(f"CollectionSpec.suite must be one of {_SUITES}, got {self.suite!r}")
        if not self.tasks or isinstance(self.tasks, str):
            raise ValueError(f"CollectionSpec.tasks must be a non-empty tuple of task names, got {self.tasks!r}")
        if self.suite == "robosuite" and not self.robots:
            raise ValueError("CollectionSpec: robosuite specs need robots=(...), e.g. ('Panda',)")
        if self.suite == "metaworld" and self.robots:
            raise ValueError(f"CollectionSpec: MetaWorld has one robot (Sawyer); pass robots=(), got {self.robots!r}")
        for name in ("camera_yaw", "camera_pitch"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1]:
                raise ValueError(f"CollectionSpec.{name} must be (low, high) with low <= high, got {lo_hi!r}")
        if not self.noise >= 0 or self.noise == float("inf"):
            raise ValueError(f"CollectionSpec.noise must be a finite std >= 0 (an action-noise std), got {self.noise}")
        if self.image_size < 16 or self.horizon < 1:
            raise ValueError(f"CollectionSpec: image_size >= 16 and horizon >= 1 expected, got {self.image_size}, {self.horizon}")

    def to_dict(self) -> dict:
        """JSON-friendly fields."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def fingerprint(self, **extra: Any) -> str:
        """A short hash of the fields (and ``extra``, e.g. the episode count and seed)."""
        blob = json.dumps({**self.to_dict(), **extra}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    @property
    def has_camera_shift(self) -> bool:
        """Whether the camera is orbited away from its target pose."""
        return tuple(self.camera_yaw) != (0.0, 0.0) or tuple(self.camera_pitch) != (0.0, 0.0)

    def episode_task(self, i: int) -> tuple[str, str | None]:
        """(task, robot) of episode ``i``."""
        task = self.tasks[i % len(self.tasks)]
        robot = self.robots[i % len(self.robots)] if self.robots else None
        return task, robot


@dataclass(frozen=True)
class ShiftSpec:
    """One shift of the study: the fixed target and one pretraining source per magnitude.

    Args:
        shift: one of :data:`SHIFTS`.
        target: where downstream demos are collected and policies evaluated.
        magnitudes: labels, in increasing shift; ``magnitudes[0]`` is in-distribution.
        sources: one :class:`CollectionSpec` per magnitude (``sources[0] == target``).
        factors: the :class:`CollectionSpec` fields this shift changes.
        description: one line per magnitude, for tables and plots.
    """

    shift: str
    target: CollectionSpec
    magnitudes: tuple[str, ...]
    sources: tuple[CollectionSpec, ...]
    factors: tuple[str, ...]
    description: tuple[str, ...] = ()

    def __post_init__(self):
        if len(self.magnitudes) != len(self.sources):
            raise ValueError(f"ShiftSpec {self.shift!r}: {len(self.magnitudes)} magnitudes but {len(self.sources)} sources")
        if len(set(self.magnitudes)) != len(self.magnitudes):
            raise ValueError(f"ShiftSpec {self.shift!r}: magnitude labels must be unique, got {self.magnitudes}")

    @property
    def in_dist(self) -> str:
        """The in-distribution magnitude's label."""
        return self.magnitudes[0]

    def source(self, magnitude: str) -> CollectionSpec:
        """The pretraining source of ``magnitude``.

        Raises:
            ValueError: an unknown magnitude (the valid labels are listed).
        """
        if magnitude not in self.magnitudes:
            raise ValueError(f"shift {self.shift!r} has no magnitude {magnitude!r}; valid: {list(self.magnitudes)}")
        return self.sources[self.magnitudes.index(magnitude)]

    def changed_fields(self, magnitude: str) -> tuple[str, ...]:
        """The :class:`CollectionSpec` fields in which ``magnitude``'s source differs from the target."""
        src, tgt = self.source(magnitude), self.target
        return tuple(f.name for f in dataclasses.fields(CollectionSpec) if getattr(src, f.name) != getattr(tgt, f.name))


def _split_of(task: str) -> str:
    if task in ML10_TRAIN:
        return "ML10-train"
    if task in ML10_TEST:
        return "ML10-test"
    return "MT50"


def make_shift_spec(
    shift: str,
    *,
    task: str | None = None,
    image_size: int | None = None,
    horizon: int | None = None,
    expert_noise: float | None = None,
    suite: str | None = None,
) -> ShiftSpec:
    """The :class:`ShiftSpec` of one of Paper B's shifts (see the module docstring for the magnitudes).

    Args:
        shift: one of :data:`SHIFTS`.

    Keyword Args:
        task: the target task (default ``"drawer-open-v3"`` for MetaWorld shifts, ``"Lift"`` for robosuite ones).
            Task / camera / colour targets must be ML10 test tasks.
        image_size: image size (default 64; Paper B uses 84 for RoboMimic, 64 for MetaWorld).
        horizon: episode step limit (default 100 for MetaWorld, 80 for robosuite Lift).
        expert_noise: the target's (and in-distribution source's) action noise (default 0.05, §4.4).
        suite: the noise shift's simulator: ``"robosuite"`` (default: Lift, as Paper B) or ``"metaworld"`` (an ML10
            test task; MetaWorld renders several times faster, which the CPU study uses). The other shifts have a
            fixed suite (task / camera / colour: MetaWorld; morphology: robosuite) and reject a different one.

    Raises:
        ValueError: an unknown shift, or a target task the shift cannot use.
    """
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; valid shifts: {list(SHIFTS)}")
    noise = 0.05 if expert_noise is None else float(expert_noise)
    size = 64 if image_size is None else int(image_size)
    replace = dataclasses.replace
    fixed = {"task": "metaworld", "camera": "metaworld", "color": "metaworld", "morphology": "robosuite"}
    if suite is not None and suite not in _SUITES:
        raise ValueError(f"suite must be one of {_SUITES}, got {suite!r}")
    if suite is not None and shift in fixed and suite != fixed[shift]:
        raise ValueError(f"the {shift} shift runs on {fixed[shift]} only; got suite={suite!r} (leave it None)")
    if shift == "noise" and suite == "metaworld":
        task = task or "drawer-open-v3"
        if task not in ML10_TEST:
            raise ValueError(f"the MetaWorld noise shift targets an ML10 test task, one of {list(ML10_TEST)}; got {task!r}")
        target = CollectionSpec("metaworld", (task,), camera="corner", noise=noise, image_size=size,
                                horizon=100 if horizon is None else int(horizon))
        levels = (noise,) + NOISE_LEVELS[1:]
        mags = tuple(f"{s:g}" for s in levels) + ("multi-op",)
        sources = tuple(replace(target, noise=s) for s in levels) + (replace(target, variation="diverse"),)
        desc = tuple(f"action noise std {s:g}" for s in levels) + (f"std {noise:g}, a random operator style per video",)
        return ShiftSpec(shift=shift, target=target, magnitudes=mags, sources=sources, factors=("noise", "variation"),
                         description=desc)
    if shift in ("task", "camera", "color"):
        task = task or "drawer-open-v3"
        if task not in ML10_TEST:
            raise ValueError(f"the {shift} shift targets an ML10 test task, one of {list(ML10_TEST)}; got {task!r}")
        target = CollectionSpec("metaworld", (task,), camera="corner", noise=noise, image_size=size,
                                horizon=100 if horizon is None else int(horizon))
        if shift == "task":
            mags = ("in-dist", "target+train", "related", "ML10-train")
            sources = (target, replace(target, tasks=(task,) + ML10_TRAIN), replace(target, tasks=ML10_RELATED[task]),
                       replace(target, tasks=ML10_TRAIN))
            desc = (f"videos of {task}", f"{task} + the 10 ML10 train tasks",
                    "ML10 train tasks on the same object: " + ", ".join(ML10_RELATED[task]), "the 10 ML10 train tasks")
            factors = ("tasks",)
        elif shift == "camera":
            mags = ("in-dist", "shift-1", "shift-2", "shift-3")
            ranges = ((0.0, 0.0), (-10.0, 10.0), (0.0, 20.0), (10.0, 30.0))
            sources = tuple(replace(target, camera_yaw=r) for r in ranges)
            desc = tuple("fixed target camera" if r == (0.0, 0.0) else f"yaw uniform in [{r[0]:+.0f}°, {r[1]:+.0f}°]" for r in ranges)
            factors = ("camera_yaw",)
        else:
            from torchrl_skills.envs.metaworld import _OBJECTS

            objects = tuple(_OBJECTS.get(task, ()))
            mags = ("in-dist", "object", "object+table", "scene")
            bodies = ((), objects, objects + ("tablelink", "RetainingWall"), ALL_GEOMS)
            sources = tuple(replace(target, color_bodies=b) for b in bodies)
            desc = ("original colours", "random colour of " + "/".join(objects) + " per video",
                    "random colours of " + "/".join(objects) + ", table and wall", "random colour of every geom")
            factors = ("color_bodies",)
    else:
        task = task or "Lift"
        target = CollectionSpec("robosuite", (task,), robots=("Panda",), camera="agentview", noise=noise,
                                image_size=size, horizon=80 if horizon is None else int(horizon))
        if shift == "noise":
            levels = (noise,) + NOISE_LEVELS[1:]
            mags = tuple(f"{s:g}" for s in levels) + ("multi-op",)
            sources = tuple(replace(target, noise=s) for s in levels) + (replace(target, variation="diverse"),)
            desc = tuple(f"action noise std {s:g}" for s in levels) + (f"std {noise:g}, a random operator style per video",)
            factors = ("noise", "variation")
        else:
            mags = ("in-dist", "+others", "held-out-5", "held-out-1")
            robot_sets = (("Panda",), ("Panda",) + MORPHOLOGY_ROBOTS, MORPHOLOGY_ROBOTS, ("UR5e",))
            sources = tuple(replace(target, robots=r) for r in robot_sets)
            desc = tuple("robots: " + ", ".join(r) for r in robot_sets)
            factors = ("robots",)
    return ShiftSpec(shift=shift, target=target, magnitudes=mags, sources=sources, factors=factors, description=desc)


# ---------------------------------------------------------------------------------------------- envs
def _camera_shift(spec: CollectionSpec):
    if not spec.has_camera_shift:
        return None
    from torchrl_skills.envs.shifts import CameraOrbit

    return CameraOrbit(spec.camera, yaw=tuple(spec.camera_yaw), pitch=tuple(spec.camera_pitch))


def _color_shift(spec: CollectionSpec):
    if not spec.color_bodies:
        return None
    from torchrl_skills.envs.shifts import ColorRandomizer

    if tuple(spec.color_bodies) == ALL_GEOMS:
        return ColorRandomizer()
    return ColorRandomizer(bodies=list(spec.color_bodies))


def make_collection_env(spec: CollectionSpec, task: str | None = None, robot: str | None = None, *, seed: int | None = None, terminate_on_success: bool = True):
    """The env of ``spec`` for one (task, robot), with its camera / colour knobs (re-drawn at every reset).

    Args:
        spec: the collection spec.
        task: one of ``spec.tasks`` (default the first).
        robot: one of ``spec.robots`` (robosuite; default the first).

    Keyword Args:
        seed: the env seed.
        terminate_on_success: end episodes at success (collection and evaluation both do).
    """
    task = task or spec.tasks[0]
    common = dict(cameras=(spec.camera,), image_size=spec.image_size, horizon=spec.horizon,
                  terminate_on_success=terminate_on_success, camera_shift=_camera_shift(spec),
                  color_shift=_color_shift(spec), seed=seed)
    if spec.suite == "metaworld":
        from torchrl_skills.envs.metaworld import MetaWorldEnv

        return MetaWorldEnv(task, split=_split_of(task), **common)
    from torchrl_skills.envs.robosuite import RobosuiteEnv

    return RobosuiteEnv(task, robot or spec.robots[0], **common)


def _make_expert(env, spec: CollectionSpec, seed: int):
    from torchrl_skills.envs.experts import make_expert

    return make_expert(env, variation=spec.variation, seed=seed, noise=spec.noise)


# ---------------------------------------------------------------------------------------------- data
def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def _dataset_complete(root: Path, fingerprint: str, num_episodes: int) -> bool:
    meta_path = root / "metadata.json"
    if not meta_path.is_file():
        return False
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError:
        return False
    return bool(meta.get("complete")) and meta.get("shift_dataset", {}).get("fingerprint") == fingerprint \
        and meta.get("num_episodes") == num_episodes


def collect_dataset(
    spec: CollectionSpec,
    root: str | os.PathLike,
    num_episodes: int,
    *,
    seed: int = 0,
    success_only: bool = False,
    max_attempts: int | None = None,
    metadata: dict | None = None,
    progress: bool = True,
):
    """Collect ``num_episodes`` expert episodes of ``spec`` into a demo dataset at ``root`` (resumable).

    Episode ``i`` (attempt ``i`` when ``success_only``) is seeded with a seed derived from ``(seed, i)``: the env
    (task variation, camera and colour draws) and the expert (its variation and noise stream) are reseeded
    with it, so a resumed collection writes the same episodes as an uninterrupted one, and two specs that
    differ in one factor get the same object placements. The task and robot of episode ``i`` follow
    :meth:`CollectionSpec.episode_task`; one env per (task, robot) is kept alive while collecting.

    Args:
        spec: what to collect.
        root: the dataset directory.
        num_episodes: how many episodes to keep.

    Keyword Args:
        seed: the base seed.
        success_only: keep only successful episodes (downstream demos), trying up to ``max_attempts``.
        max_attempts: the attempt budget with ``success_only`` (default ``3 * num_episodes``).
        metadata: extra metadata for the dataset.
        progress: show a progress bar.

    Returns:
        the :class:`~torchrl_skills.data.DemoDataset` at ``root``.

    Raises:
        ValueError: ``num_episodes < 1``, or fewer successes than asked within ``max_attempts``.
    """
    from torchrl_skills.data import DemoDataset, DemoWriter
    from torchrl_skills.utils.run import progress as progress_bar

    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    root = Path(root)
    max_attempts = max_attempts or (3 * num_episodes if success_only else num_episodes)
    fingerprint = spec.fingerprint(num_episodes=num_episodes, seed=seed, success_only=success_only)
    if _dataset_complete(root, fingerprint, num_episodes):
        return DemoDataset.open(root)
    resume = (root / "metadata.json").is_file()
    if resume:
        meta = json.loads((root / "metadata.json").read_text())
        if meta.get("shift_dataset", {}).get("fingerprint") != fingerprint:
            raise ValueError(
                f"{root}: holds a different dataset (fingerprint {meta.get('shift_dataset', {}).get('fingerprint')!r}, "
                f"expected {fingerprint!r}); delete the folder or pick another root"
            )
    # proprio differs in size across robots (Panda 9, UR5e 12, IIWA / Jaco / Kinova3 13): a dataset that mixes
    # robots keeps only the entries every robot shares (images, object state, actions); pretraining needs no more
    dropped = robot_specific_entries(spec)
    info = {"fingerprint": fingerprint, "spec": spec.to_dict(), "seed": seed, "success_only": success_only,
            "dropped_entries": [".".join(k) for k in dropped]}
    writer = DemoWriter(root, metadata={**(metadata or {}), "shift_dataset": info}, resume=resume)
    # attempts made so far (with success_only, failed attempts leave no episode behind), kept next to the data
    attempts_file = root.with_name(root.name + ".attempts.json")
    kept = writer.num_episodes
    done_attempts = kept
    if resume and attempts_file.is_file():
        done_attempts = max(kept, int(json.loads(attempts_file.read_text()).get("attempts", kept)))
    from torchrl_skills.envs.collect import collect_episodes

    envs: dict = {}
    bar = progress_bar(total=num_episodes, initial=kept, desc=f"collect {spec.suite}:{'+'.join(spec.tasks)[:30]}",
                       disable=None if progress else True)
    attempt = done_attempts
    try:
        while kept < num_episodes:
            if attempt >= max_attempts:
                raise ValueError(
                    f"{root}: only {kept} successful episodes of {num_episodes} in {max_attempts} attempts "
                    f"(spec {spec}); raise max_attempts or lower the expert noise"
                )
            index = attempt if success_only else kept
            task, robot = spec.episode_task(index)
            if (task, robot) not in envs:
                env = make_collection_env(spec, task, robot, seed=seed)
                envs[(task, robot)] = (env, _make_expert(env, spec, seed))
            env, expert = envs[(task, robot)]
            name = task if robot is None else f"{task}/{robot}"

            def keep(td, info, name=name):
                # the attempt count first: a kill never repeats an attempt
                _write_json(attempts_file, {"attempts": info["attempt"] + 1})
                writer.add_episode(td.exclude(*dropped) if dropped else td, task=name)

            # one attempt of the shared collection loop (envs/collect.py): episode ``index`` is seeded with
            # episode_seed(seed, index) for the env and the expert, and ends at success or the horizon
            res = collect_episodes(env, expert, 1, success_only=success_only, seed=seed, start_attempt=index,
                                   max_attempts=1, max_steps=spec.horizon, callback=keep, warn_short=False)
            attempt += 1
            if not res.kept:
                _write_json(attempts_file, {"attempts": attempt})
                continue
            kept += 1
            bar.update(1)
        writer.close({"num_attempts": attempt})
    finally:
        bar.close()
        for env, _ in envs.values():
            env.close()
    return DemoDataset.open(root)


def robot_specific_entries(spec: CollectionSpec) -> tuple[tuple[str, ...], ...]:
    """The entries a dataset of ``spec`` leaves out: the proprio state when it mixes robots, else none.

    Examples:
        >>> robot_specific_entries(make_shift_spec("morphology").source("held-out-5"))
        (('observation', 'state'), ('next', 'observation', 'state'))
        >>> robot_specific_entries(make_shift_spec("morphology").source("held-out-1"))
        ()
    """
    from torchrl_skills import keys

    if len(set(spec.robots)) <= 1:
        return ()
    return (keys.STATE, (keys.NEXT, *keys.STATE))


def _dataset_root(root, spec: CollectionSpec, kind: str, num: int, seed: int) -> Path:
    return Path(root) / spec.suite / f"{kind}-{spec.fingerprint(num_episodes=num, seed=seed, kind=kind)}"


def make_shift_dataset(
    shift: str | ShiftSpec,
    magnitude: str,
    root: str | os.PathLike,
    num_videos: int,
    *,
    seed: int = 0,
    progress: bool = True,
    **spec_kwargs,
):
    """The pretraining videos of one shift magnitude (built once, then reused from ``root``).

    Args:
        shift: a shift name or a :class:`ShiftSpec`.
        magnitude: one of the spec's magnitude labels.
        root: the cache directory.
        num_videos: how many videos (200 in Paper B).

    Keyword Args:
        seed: the base seed (the same for every magnitude, so placements line up).
        progress: show a progress bar.
        **spec_kwargs: passed to :func:`make_shift_spec` when ``shift`` is a name.

    Returns:
        a :class:`~torchrl_skills.data.DemoDataset`.

    Examples:
        >>> ds = make_shift_dataset("camera", "shift-1", "/tmp/shift_data", num_videos=2)  # doctest: +SKIP
        >>> ds.num_episodes  # doctest: +SKIP
        2
    """
    spec = shift if isinstance(shift, ShiftSpec) else make_shift_spec(shift, **spec_kwargs)
    source = spec.source(magnitude)
    path = _dataset_root(root, source, "videos", num_videos, seed)
    meta = {"shift": spec.shift, "magnitude": magnitude, "role": "pretraining videos"}
    return collect_dataset(source, path, num_videos, seed=seed, metadata=meta, progress=progress)


def make_target_demos(
    shift: str | ShiftSpec,
    root: str | os.PathLike,
    num_demos: int,
    *,
    seed: int = 1,
    role: str = "demos",
    success_only: bool = True,
    progress: bool = True,
    **spec_kwargs,
):
    """Successful expert demos in the shift's target env (downstream BC data; ``first_n`` gives the n-demo sets).

    Use a different ``seed`` for the training demos and for the held-out validation demos (and both different
    from the pretraining videos' seed).

    Args:
        shift: a shift name or a :class:`ShiftSpec`.
        root: the cache directory.
        num_demos: how many successful demos.

    Keyword Args:
        seed: the base seed (default 1; pretraining videos use 0).
        role: a label stored in the metadata (``"demos"``, ``"validation"``).
        success_only: keep successful episodes only (turn off for episodes too short to succeed, e.g. smoke tests).
        progress: show a progress bar.
        **spec_kwargs: passed to :func:`make_shift_spec` when ``shift`` is a name.
    """
    spec = shift if isinstance(shift, ShiftSpec) else make_shift_spec(shift, **spec_kwargs)
    path = _dataset_root(root, spec.target, role if success_only else f"{role}-any", num_demos, seed)
    meta = {"shift": spec.shift, "role": role}
    return collect_dataset(spec.target, path, num_demos, seed=seed, success_only=success_only, metadata=meta,
                           progress=progress)
