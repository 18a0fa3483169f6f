"""Task registry: one :class:`TaskSpec` per task, shared by every recipe, and :func:`make_env`.

Names are ``"<suite>/<task>"``: ``"robosuite/Lift"``, ``"metaworld/reach-v3"``, ... The robosuite entries
live here; the MetaWorld entries come from ``torchrl_skills.envs.metaworld.metaworld_task_specs()`` and are
loaded lazily the first time the registry is read (importing this module imports no simulator).

**The robosuite suite (Paper A's Table 1).** Twelve tasks with scripted experts share one set of skills
(reach, grasp, lift, carry, place, release). Eight are robosuite's own tasks and are ``"train"``; four
are **variations** held out as ``"test"``: their skills recur in the training tasks, their goal or
combination is new. A variation runs in a robosuite env (``TaskSpec.env_name`` is the variation's name;
:data:`~torchrl_skills.envs.experts.tasks.TASK_ENVS` maps it to the env) with its own success check:

* ``robosuite/LiftHigh``: lift the cube 15 cm above its start (Lift lifts it about 4 cm) and hold it;
* ``robosuite/StackGreenOnRed``: the green cube on the red one (Stack puts red on green);
* ``robosuite/PickPlaceCanToBreadBin``: the can into the bread's bin quadrant;
* ``robosuite/PickPlaceMilkToCanBin``: the milk carton into the can's bin quadrant.

:data:`PAPER_A_SUITE` lists them by split. ``robosuite/Door`` has no expert (and no object-state slots: it is
built with ``object_state_layout="raw"``); it is ``"train"``. MetaWorld follows ML10's train / test classes.

**LIBERO** (``"libero/<suite>/<task>"``, e.g. ``"libero/libero_90/KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet"``):
every task of LIBERO's five suites and of LIBERO-PRO's perturbed suites, with its language, from a static table
(``torchrl_skills.envs._libero_tasks``), registered the first time a ``libero/`` name or the ``"libero"`` suite is
asked for. ``TaskSpec.suite`` is ``"libero"``, ``splits`` is the LIBERO suite: ``list_tasks(suite="libero",
split="libero_90")``. Building one needs the LIBERO profile (:mod:`torchrl_skills.envs.libero`); without it
:func:`make_env` raises an ImportError that gives the install command.

Examples:
    >>> spec = get_task("robosuite/Lift")
    >>> spec.env_name, spec.horizon, spec.language_instruction
    ('Lift', 200, 'lift the red cube')
    >>> [t.name for t in list_tasks(suite="robosuite", split="test")]
    ['robosuite/LiftHigh', 'robosuite/StackGreenOnRed', 'robosuite/PickPlaceCanToBreadBin', 'robosuite/PickPlaceMilkToCanBin']
    >>> len(PAPER_A_SUITE["train"]), len(PAPER_A_SUITE["test"])
    (8, 4)
"""
from __future__ import annotations

import importlib
import logging

from torchrl_skills.envs._task_table import TASKS, TaskSpec

__all__ = ["TaskSpec", "TASKS", "PAPER_A_SUITE", "register_task", "get_task", "list_tasks", "task_index", "make_env",
           "dataset_task_name"]

log = logging.getLogger(__name__)


#: The robosuite suite of Paper A's Table 1, by split: tasks with scripted experts whose skills are shared;
#: the ``"test"`` tasks are variations (new goals / combinations of the training tasks' skills).
PAPER_A_SUITE: dict[str, list[str]] = {
    "train": [
        "robosuite/Lift", "robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlaceMilk", "robosuite/PickPlaceBread",
        "robosuite/PickPlaceCereal", "robosuite/NutAssemblySquare", "robosuite/NutAssemblyRound",
    ],
    "test": [
        "robosuite/LiftHigh", "robosuite/StackGreenOnRed", "robosuite/PickPlaceCanToBreadBin", "robosuite/PickPlaceMilkToCanBin",
    ],
}

_metaworld_loaded = False
_libero_loaded = False


def register_task(spec: TaskSpec, *, overwrite: bool = False) -> TaskSpec:
    """Add a task to the registry.

    Raises:
        ValueError: the name is taken (pass ``overwrite=True`` to replace it).
    """
    if spec.name in TASKS and not overwrite and TASKS[spec.name] != spec:
        raise ValueError(f"task {spec.name!r} is already registered; pass overwrite=True to replace it")
    TASKS[spec.name] = spec
    return spec


def _load_metaworld() -> None:
    """Register the MetaWorld specs once, if ``torchrl_skills.envs.metaworld`` exists."""
    global _metaworld_loaded
    if _metaworld_loaded:
        return
    _metaworld_loaded = True
    try:
        module = importlib.import_module("torchrl_skills.envs.metaworld")
    except ModuleNotFoundError as err:
        if err.name in ("torchrl_skills.envs.metaworld", "metaworld"):
            log.debug("MetaWorld tasks not registered: %s", err)
            return
        raise
    specs = getattr(module, "metaworld_task_specs", None)
    if specs is None:
        log.debug("torchrl_skills.envs.metaworld has no metaworld_task_specs(); no MetaWorld tasks registered")
        return
    for spec in specs():
        if spec.name not in TASKS:
            TASKS[spec.name] = spec


def _load_libero() -> None:
    """Register the LIBERO / LIBERO-PRO specs once (a static table: LIBERO itself is not imported)."""
    global _libero_loaded
    if _libero_loaded:
        return
    _load_metaworld()  # keep registration order (and task_index) independent of which suite is asked for first
    _libero_loaded = True
    from torchrl_skills.envs.libero import libero_task_specs

    for spec in libero_task_specs():
        if spec.name not in TASKS:
            TASKS[spec.name] = spec


def get_task(name: str) -> TaskSpec:
    """The spec of a registered task.

    Args:
        name: ``"<suite>/<task>"``; a bare robosuite task name (``"Lift"``) is accepted too.

    Raises:
        ValueError: an unknown name (the valid names are listed).
    """
    if name in TASKS:
        return TASKS[name]
    if f"robosuite/{name}" in TASKS:
        return TASKS[f"robosuite/{name}"]
    _load_metaworld()
    if name in TASKS:
        return TASKS[name]
    if name.startswith("libero/"):
        _load_libero()
        if name in TASKS:
            return TASKS[name]
        suites = sorted({s.splits[0] for s in TASKS.values() if s.suite == "libero"})
        raise ValueError(f"unknown LIBERO task {name!r}: names are 'libero/<suite>/<task>', suites {suites}; "
                         "list_tasks(suite='libero', split='<suite>') lists the tasks of one")
    raise ValueError(f"unknown task {name!r}; registered tasks: {[n for n in TASKS if not n.startswith('libero/')]} "
                     "and the LIBERO tasks of list_tasks(suite='libero')")


def dataset_task_name(task: str, names) -> str | None:
    """The name under which a demo dataset's task table (``names``) holds the registry task ``task``: its registry
    name (collected demos: ``"robosuite/Lift"``) or its env name (imported or synthetic demos: ``"Lift"``; a LIBERO
    file's ``<TASK>``); None when it holds neither.

    Examples:
        >>> dataset_task_name("robosuite/Lift", {"Lift", "Stack"}), dataset_task_name("robosuite/Lift", {"Stack"})
        ('Lift', None)
    """
    spec = get_task(task)
    return next((n for n in (spec.name, spec.env_name) if n in names), None)


def list_tasks(suite: str | None = None, split: str | None = None, *, with_expert: bool = False) -> list[TaskSpec]:
    """Registered tasks, optionally filtered by suite and split, in registration order.

    Args:
        suite: ``"robosuite"``, ``"metaworld"``, ``"libero"`` or None (all).
        split: ``"train"``, ``"test"``, ... (LIBERO: the LIBERO suite, ``"libero_90"``, ...) or None (all).

    Keyword Args:
        with_expert: keep only the tasks that have a scripted expert
            (:func:`torchrl_skills.envs.experts.supported_tasks`).

    Examples:
        >>> [t.env_name for t in list_tasks(suite="robosuite", split="train", with_expert=True)][:3]
        ['Lift', 'Stack', 'PickPlaceCan']
    """
    if suite != "robosuite":
        _load_metaworld()
    if suite in (None, "libero"):
        _load_libero()
    suites = {s.suite for s in TASKS.values()}
    if suite is not None and suite not in suites and suite not in ("robosuite", "metaworld"):
        raise ValueError(f"unknown suite {suite!r}; valid suites: {sorted(suites)}")
    out = [s for s in TASKS.values() if (suite is None or s.suite == suite) and (split is None or split in s.splits)]
    if with_expert:
        from torchrl_skills.envs.experts import supported_tasks

        experts = set(supported_tasks("robosuite"))
        if suite != "robosuite" and any(s.suite == "metaworld" for s in out):
            experts |= set(supported_tasks("metaworld"))
        out = [s for s in out if s.name in experts]
    return out


def task_index(name: str, suite: str | None = None, split: str | None = None) -> int:
    """Position of a task in ``list_tasks(suite, split)``: a stable integer ``task_id``.

    Examples:
        >>> task_index("robosuite/PickPlaceCan", suite="robosuite")
        2
    """
    spec = get_task(name)
    names = [s.name for s in list_tasks(suite, split)]
    if spec.name not in names:
        raise ValueError(f"task {spec.name!r} is not in list_tasks(suite={suite!r}, split={split!r}): {names}")
    return names.index(spec.name)


def _resolve(builder: str):
    module, _, attr = builder.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ModuleNotFoundError, AttributeError) as err:
        raise ImportError(f"cannot import the env builder {builder!r}: {err}") from err


def make_env(name: str, **kwargs):
    """Build the env of a registered task.

    ``kwargs`` override the spec's own ``kwargs`` and go to the env constructor (for robosuite:
    :class:`~torchrl_skills.envs.robosuite.RobosuiteEnv`'s arguments, e.g. ``cameras=()``, ``robot="Sawyer"``).

    Raises:
        ValueError: an unknown task name.

    Examples:
        >>> env = make_env("robosuite/Lift", cameras=(), seed=0)  # doctest: +SKIP
        >>> env.reset()["observation", "state"].shape  # doctest: +SKIP
        torch.Size([9])
    """
    spec = get_task(name)
    builder = _resolve(spec.builder)
    return builder(task=spec.env_name, **{**spec.kwargs, **kwargs})
