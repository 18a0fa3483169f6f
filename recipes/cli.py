"""The one console script: ``torchrl-skills <job> [--preset NAME] [key=value ...]``.

Each job is a module of :mod:`torchrl_skills.recipes` exposing ``PRESETS`` (name -> config factory)
and ``main(cfg) -> dict``. ``torchrl-skills list`` prints the jobs, ``torchrl-skills <job> --show``
prints the resolved config without running it.
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

from torchrl_skills.utils.config import apply_overrides, config_to_dict

#: job name -> module under torchrl_skills.recipes
JOBS = {
    "env-tour": "env_tour",
    "collect-demos": "collect_demos",
    "pretrain-skills": "pretrain_skills",
    "finetune-skills": "finetune_skills",
    "train-bc": "train_bc",
    "skills-pipeline": "skills_pipeline",
    "study-shift": "study_shift",
    "pretrain-prise": "pretrain_prise",
    "finetune-prise": "finetune_prise",
    "task-prediction": "task_prediction",
}


def load_job(name: str):
    """Import the recipe module of job ``name``.

    Raises:
        ValueError: an unknown job (the valid names are listed).
    """
    if name not in JOBS:
        raise ValueError(f"unknown job {name!r}; valid jobs: {sorted(JOBS)}")
    return importlib.import_module(f"torchrl_skills.recipes.{JOBS[name]}")


def available_jobs() -> list[str]:
    """Jobs whose module imports (a job still under construction is skipped)."""
    out = []
    for name, mod in JOBS.items():
        try:
            importlib.import_module(f"torchrl_skills.recipes.{mod}")
        except ModuleNotFoundError as err:
            if err.name == f"torchrl_skills.recipes.{mod}":
                continue
            raise
        out.append(name)
    return out


def make_config(job: str, preset: str = "cpu", overrides=()):
    """Build a job's config from a preset and ``key=value`` overrides."""
    module = load_job(job)
    if preset not in module.PRESETS:
        raise ValueError(f"job {job!r} has no preset {preset!r}; valid presets: {sorted(module.PRESETS)}")
    return apply_overrides(module.PRESETS[preset](), list(overrides))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchrl-skills", description=__doc__.split("\n")[0])
    parser.add_argument("job", help="job to run, or 'list'")
    parser.add_argument("--preset", default="cpu", help="smoke | cpu | paper (default: cpu)")
    parser.add_argument("--show", action="store_true", help="print the resolved config and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. train.epochs=3")
    args = parser.parse_intermixed_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.job == "list":
        for name in available_jobs():
            doc = (load_job(name).__doc__ or "").strip().split("\n")[0]
            print(f"{name:18s} {doc}")
        return 0
    try:
        module = load_job(args.job)
        cfg = make_config(args.job, args.preset, args.overrides)
    except (ValueError, KeyError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    if args.show:
        print(json.dumps(config_to_dict(cfg), indent=2))
        return 0
    try:
        metrics = module.main(cfg)
    except (ValueError, KeyError, TypeError, FileNotFoundError) as err:
        # Bad input (unknown task, malformed dataset, ...): the message says what and how to fix it.
        if args.verbose:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"torchrl-skills {args.job}: error: {msg} (rerun with -v for the traceback)", file=sys.stderr)
        return 2
    print(json.dumps(metrics, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
