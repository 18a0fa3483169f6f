"""The docs are tested: every ``torchrl-skills`` command in README.md and docs/ resolves, every Python snippet runs.

* **Commands.** Each command line in a ``bash`` block, and each inline ```torchrl-skills ...``` in the prose, is
  parsed by the CLI itself with ``--show`` added: the job, the preset and every ``key=value`` override must exist
  (a stale field name, or the vocabulary of another job, fails here). Placeholders (``<job>``, ``DIR``, ``...``) and
  shell variables are left out of that check.
* **Python.** Every ```python block runs, in a temporary directory, after the blocks before it in the same file
  (one namespace per file, as a reader would run them), with the small prelude of :data:`PRELUDES` that makes the
  data it assumes (``episodes``, HDF5 files). Blocks that need a long run are in :data:`SLOW` (run with
  ``-m slow``); blocks that cannot run here are in :data:`SKIP`, with the reason. API signatures are ```text blocks.
  ``test_every_python_block_is_classified`` fails on a new block nobody has looked at.
"""
from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
PLACEHOLDER = re.compile(r"<[^>]*>|\.\.\.|\bDIR\b|\|")

#: "file:line of the ```python fence" -> code run before the block (the data the snippet assumes)
PRELUDES = {
    "data.md:7": (
        "from torchrl_skills.testing import make_episode\n"
        "episodes = [make_episode(60, image_size=8, seed=i) for i in range(12)]\n"
    ),
    "data.md:171": (
        "from pathlib import Path\n"
        "from torchrl_skills.testing import write_robomimic_hdf5, write_libero_hdf5\n"
        "Path('lift/ph').mkdir(parents=True)\n"
        "write_robomimic_hdf5('lift/ph/image.hdf5', 3, image_size=8)\n"
        "Path('libero_90').mkdir()\n"
        "for i in range(2):\n"
        "    write_libero_hdf5(f'libero_90/KITCHEN_SCENE{i}_put_the_bowl_demo.hdf5', 2, image_size=8, seed=i)\n"
    ),
    "skills-model.md:10": (
        "from torchrl_skills.envs import make_env\n"
        "from torchrl_skills.modules import SkillModelConfig\n"
        "from torchrl_skills.testing import tiny_skill_batch\n"
        "batch = tiny_skill_batch(2, 5, config=SkillModelConfig(num_tasks=90), image_size=84)\n"
        "env = make_env('robosuite/Lift', cameras=('agentview', 'robot0_eye_in_hand'), image_size=84, task_id=0,\n"
        "               seed=0)\n"
    ),
}
#: blocks that take minutes: run with ``-m slow``
SLOW = {
    "collect-demos.md:159": "collects 10 robosuite demos twice at 64 px",
    "skills-model.md:10": "builds the paper-size skill model and rolls it out for 600 steps",
}
#: blocks that cannot run in a test, and why
SKIP = {
    "prise.md:88": "needs a finetune-prise checkpoint (the recipe itself is tested in tests/recipes/test_prise_recipes.py)",
}


def _blocks(path: Path):
    """(fence line, language, text) of every fenced block."""
    lines = path.read_text().splitlines()
    out, lang, start, buf = [], None, 0, []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if s.startswith("```"):
            if lang is None:
                lang, start, buf = (s[3:].strip() or "text"), i, []
            else:
                out.append((start, lang, "\n".join(buf)))
                lang = None
            continue
        if lang is not None:
            buf.append(line)
    return out


def _commands():
    """(where, argv after ``torchrl-skills``) of every documented command."""
    found = []
    for path in DOCS:
        for start, lang, text in _blocks(path):
            if lang not in ("bash", "sh", "console", "shell"):
                continue
            joined = text.replace("\\\n", " ")
            for k, line in enumerate(joined.splitlines()):
                if "torchrl-skills " in line and not line.strip().startswith("#"):
                    found.append((f"{path.name}:{start + 1 + k}", line))
        in_fence = False
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip().startswith("```"):
                in_fence = not in_fence
                continue
            if not in_fence:
                found += [(f"{path.name}:{i}", m.group(1)) for m in re.finditer(r"`(torchrl-skills [^`]+)`", line)]
    out = []
    for where, line in found:
        tokens = shlex.split(line, comments=True)
        idx = next(i for i, t in enumerate(tokens) if t.endswith("torchrl-skills"))
        argv = tokens[idx + 1:]
        argv = argv[: argv.index("&&")] if "&&" in argv else argv
        if not argv or any(PLACEHOLDER.search(t) for t in argv):
            continue
        out.append((where, [t for t in argv if not t.startswith("$")]))
    return out


COMMANDS = _commands()


def test_the_docs_have_commands():
    assert len(COMMANDS) >= 40, len(COMMANDS)


@pytest.mark.parametrize("where,argv", COMMANDS, ids=[w for w, _ in COMMANDS])
def test_documented_command_resolves(where, argv, capsys):
    from torchrl_skills.recipes import cli

    if argv[0] == "list" or "--help" in argv or "-h" in argv:
        assert cli.main(argv) == 0, where
        return
    if argv[0] == "verify":  # its arguments are paths, checked when it runs
        assert argv[0] in cli.JOBS
        return
    try:
        rc = cli.main(argv + ["--show"])
    except SystemExit as err:  # argparse: an unknown job, preset or field
        pytest.fail(f"{where}: `torchrl-skills {' '.join(argv)}` does not resolve: {capsys.readouterr().err.strip()} "
                    f"(exit {err.code})")
    assert rc == 0, where


def _python_blocks():
    out = []
    for path in DOCS:
        blocks = [(f"{path.name}:{start}", text) for start, lang, text in _blocks(path) if lang == "python"]
        if blocks:
            out.append((path.name, blocks))
    return out


PY = _python_blocks()


def test_every_python_block_is_classified():
    """A new ```python block must run as it is, or get a prelude, a SLOW or a SKIP entry here."""
    names = {where for _, blocks in PY for where, _ in blocks}
    stale = sorted((set(PRELUDES) | set(SLOW) | set(SKIP)) - names)
    assert not stale, f"entries for blocks that are gone (did the line move?): {stale}"


def _run_file(blocks, tmp_path, monkeypatch, slow: bool):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TORCHRL_SKILLS_NO_PROGRESS", "1")
    namespace: dict = {"__name__": "__docs__"}
    ran = 0
    for where, text in blocks:
        if where in SKIP or (where in SLOW and not slow):
            continue
        if where in PRELUDES:
            exec(compile(PRELUDES[where], f"<prelude {where}>", "exec"), namespace)
        try:
            exec(compile(text, where, "exec"), namespace)
        except Exception as err:  # noqa: BLE001 - report the doc and line
            raise AssertionError(f"{where}: the snippet fails: {type(err).__name__}: {err}") from err
        ran += 1
    return ran


@pytest.mark.parametrize("doc", [name for name, _ in PY])
def test_python_snippets_run(doc, tmp_path, monkeypatch):
    blocks = dict(PY)[doc]
    if all(w in SLOW or w in SKIP for w, _ in blocks):
        pytest.skip(f"every block of {doc} is slow or skipped")
    assert _run_file(blocks, tmp_path, monkeypatch, slow=False) >= 1


@pytest.mark.slow
@pytest.mark.parametrize("where", sorted(SLOW))
def test_slow_python_snippets_run(where, tmp_path, monkeypatch):
    doc = where.split(":")[0]
    blocks = dict(PY)[doc]
    upto = [b for b in blocks if int(b[0].split(":")[1]) <= int(where.split(":")[1])]
    _run_file([b for b in upto if b[0] not in SLOW or b[0] == where], tmp_path, monkeypatch, slow=True)
