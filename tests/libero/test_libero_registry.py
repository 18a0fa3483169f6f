"""LIBERO in the registry, the protocol's constants and the profile's errors: no LIBERO needed (runs in every venv)."""
import inspect
import os
import subprocess
import sys
import types

import pytest

from torchrl_skills.envs import get_task, list_tasks, make_env, task_index
from torchrl_skills.envs.libero import (
    LIBERO_PRO_SUITES,
    LIBERO_SUITES,
    PROTOCOL,
    LiberoEnv,
    libero_available,
    libero_protocol_episodes,
    libero_task_names,
)
from torchrl_skills.envs.robosuite import check_robosuite_version

LIBERO_90_0 = "libero/libero_90/KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet"


def test_registry_knows_every_libero_suite_and_task():
    specs = list_tasks(suite="libero")
    assert len(specs) == 130 + 16 * 10  # LIBERO's five suites + LIBERO-PRO's object / language / swap / task
    assert {s.splits[0] for s in specs} == set(LIBERO_SUITES + LIBERO_PRO_SUITES)
    assert [len(list_tasks(suite="libero", split=s)) for s in LIBERO_SUITES] == [10, 10, 10, 10, 90]
    spec = get_task(LIBERO_90_0)
    assert (spec.suite, spec.env_name, spec.kwargs, spec.horizon) == (
        "libero", "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet", {"suite": "libero_90"}, 600)
    assert spec.language_instruction == "close the top drawer of the cabinet"
    assert libero_task_names("libero_90")[0] == spec.env_name
    # LIBERO-PRO's language suite rewrites the instruction of the same scene
    lan = list_tasks(suite="libero", split="libero_goal_lan")
    assert len(lan) == 10 and all(s.language_instruction for s in lan)


def test_libero_names_do_not_move_other_task_indices():
    before = task_index("metaworld/reach-v3")
    list_tasks(suite="libero")
    assert task_index("metaworld/reach-v3") == before
    assert task_index("robosuite/Lift") == 0


def test_unknown_libero_names():
    with pytest.raises(ValueError, match="unknown LIBERO task .*libero_90"):
        get_task("libero/libero_90/no_such_task")
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_1000'"):
        libero_task_names("libero_1000")


def test_registry_lists_libero_without_importing_it():
    code = ("import sys; from torchrl_skills.envs import list_tasks, get_task; list_tasks(suite='libero'); "
            f"get_task({LIBERO_90_0!r}); print(sorted(m for m in ('libero', 'robosuite', 'bddl') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.skipif(libero_available(), reason="LIBERO is importable here: the error path cannot be reached")
def test_make_env_without_libero_names_the_install_command():
    with pytest.raises(ImportError, match=r"scripts/install_libero\.sh.*scripts/with_libero\.sh"):
        make_env(LIBERO_90_0)


def test_robosuite_envs_refuse_another_robosuite():
    with pytest.raises(ImportError, match=r"needs robosuite 1\.5\.x, but robosuite 1\.4\.0 is imported.*LIBERO"):
        check_robosuite_version(types.SimpleNamespace(__version__="1.4.0", __file__="/x/robosuite/__init__.py"))
    check_robosuite_version(types.SimpleNamespace(__version__="1.5.2"))


def test_protocol_is_paper_a_reference_code():
    assert (PROTOCOL.rollouts, PROTOCOL.max_steps, PROTOCOL.init_states, PROTOCOL.settle_steps,
            PROTOCOL.settle_action, PROTOCOL.image_size) == (20, 600, 50, 5, "zeros", 128)
    kw = libero_protocol_episodes()
    assert (kw["num_episodes"], kw["max_steps"], kw["episode_seeds"]) == (20, 600, list(range(20)))
    assert libero_protocol_episodes(2, first=49)["episode_seeds"] == [49, 50]
    defaults = {k: p.default for k, p in inspect.signature(LiberoEnv.__init__).parameters.items()}
    assert (defaults["max_episode_steps"], defaults["settle_steps"], defaults["settle_action"], defaults["image_size"],
            defaults["init_state_mode"], defaults["image_flip"]) == (600, 5, "zeros", 128, "cycle", "vertical")
    with pytest.raises(ValueError, match="rollouts must be >= 1"):
        libero_protocol_episodes(0)


def test_bad_options_are_refused_before_building():
    with pytest.raises(ValueError, match="image_flip must be one of"):
        LiberoEnv("libero_90", 0, image_flip="horizontal")
    with pytest.raises(ValueError, match="settle_action must be one of"):
        LiberoEnv("libero_90", 0, settle_action="close")
    with pytest.raises(TypeError, match="needs task_suite and task_id"):
        LiberoEnv("libero_90")
