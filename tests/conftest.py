import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("TORCHRL_SKILLS_NO_PROGRESS", "1")

import torch  # noqa: E402

# Tiny nets: one thread is faster than two (less sync overhead) and steadier on a shared 2-core box.
torch.set_num_threads(1)


# ---------------------------------------------------------------------------- hygiene (issue 29)
# The suite must not write into the checkout: every test works in its own temporary directory. The guard lists the
# checkout's untracked and ignored files at the start of the session and fails the session if any new one appears
# (build products of the install itself are not counted).
from pathlib import Path  # noqa: E402
import subprocess  # noqa: E402

_ROOT = Path(__file__).resolve().parent.parent
_ALLOWED = (".venv/", ".libero/", ".gl/", ".pytest_cache/", "build/", "dist/")


def _stray_files() -> set[str] | None:
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--ignored=matching", "--untracked-files=all"],
                             cwd=_ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None  # not a git checkout (an sdist, say): nothing to compare with
    files = set()
    for line in out.splitlines():
        if line[:2] not in ("??", "!!"):
            continue
        path = line[3:]
        if path.startswith(_ALLOWED) or "__pycache__" in path or ".egg-info/" in path or path.endswith(".pyc"):
            continue
        if path.endswith("/"):  # an ignored directory (runs/, wandb/, ...): every file in it
            for sub, _, names in os.walk(_ROOT / path):
                rel = Path(sub).relative_to(_ROOT).as_posix()
                if "__pycache__" not in rel:
                    files.update(f"{rel}/{n}" for n in names)
        else:
            files.add(path)
    return files


def pytest_sessionstart(session):
    session.config._stray_before = _stray_files()


def pytest_sessionfinish(session, exitstatus):
    before = getattr(session.config, "_stray_before", None)
    if before is None or getattr(session.config, "workerinput", None) is not None:
        return
    after = _stray_files() or set()
    new = sorted(after - before)
    if new:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        msg = (f"the test session wrote {len(new)} file(s) into the checkout {_ROOT} (tests must write only under "
               f"their tmp_path): {', '.join(new[:10])}{' ...' if len(new) > 10 else ''}")
        if reporter is not None:
            reporter.write_line(f"ERROR: {msg}", red=True)
        session.exitstatus = 1
