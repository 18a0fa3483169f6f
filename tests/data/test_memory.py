"""reuse_freed_memory: applied in a separate process (it changes the allocator of the whole process)."""
import pathlib
import subprocess
import sys

import pytest

import torchrl_skills.data.memory as memory

SRC = pathlib.Path(memory.__file__)


def test_reuse_freed_memory_in_subprocess():
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('m', {str(SRC)!r})\n"
        "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)\n"
        "print(m.reuse_freed_memory(1 << 28))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out in ("True", "False")
    if sys.platform.startswith("linux") and "glibc" in " ".join(__import__("platform").libc_ver()).lower():
        assert out == "True"


def test_reuse_freed_memory_rejects_bad_threshold():
    with pytest.raises(ValueError, match="threshold_bytes must be positive"):
        memory.reuse_freed_memory(0)
