"""The package layout contract: mapped folders are installed, every package is listed."""
import pathlib
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _declared():
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])


def test_every_package_folder_is_declared():
    mapping = {"torchrl_skills": "torchrl_skills", "envs": "torchrl_skills.envs", "recipes": "torchrl_skills.recipes"}
    found = set()
    for top, name in mapping.items():
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top).parts
            found.add(".".join((name,) + rel))
    missing = found - _declared()
    assert not missing, f"add these to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"


def test_mapped_packages_import():
    import torchrl_skills.envs
    import torchrl_skills.recipes.cli as cli

    assert pathlib.Path(torchrl_skills.envs.__file__).parent.name == "envs"
    assert "collect-demos" in cli.JOBS


def test_ci_runs_the_readme_test_command_verbatim():
    """CI must run the README's test command: the command under "Run the tests" is the last line of .ci/run."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme.split("Run the tests", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0].strip()
    ci = [ln for ln in (root / ".ci" / "run").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert ci[-1] == block
