"""Run the docstring examples of the mapped packages (torchrl_skills.envs, torchrl_skills.recipes).

pytest's ``--doctest-modules`` imports a file by its path, which for ``envs/x.py`` would load a second
copy of the module as ``envs.x`` next to the installed ``torchrl_skills.envs.x``. Running them here,
through their installed names, keeps one copy of every module.
"""
import doctest
import importlib
import pkgutil

import pytest

import torchrl_skills.envs
import torchrl_skills.recipes


def _modules():
    for pkg in (torchrl_skills.envs, torchrl_skills.recipes):
        yield pkg.__name__
        for info in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + "."):
            yield info.name


@pytest.mark.parametrize("name", sorted(_modules()))
def test_docstring_examples(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    failures: list[str] = []
    for test in finder.find(module, name):
        runner.run(test, out=failures.append)
    assert runner.failures == 0, "".join(failures)
