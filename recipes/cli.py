"""The one console script: ``torchrl-skills <job> [--preset NAME] [key=value ...]``.

Each job is a module of :mod:`torchrl_skills.recipes` exposing ``PRESETS`` (name -> config factory)
and ``main(cfg) -> dict``. ``torchrl-skills list`` prints the jobs, ``torchrl-skills <job> --show``
prints the resolved config without running it. The training jobs of :data:`DDP_JOBS` run in N processes with
``--nproc N`` (which launches ``torchrun --standalone --nproc_per_node=N -m torchrl_skills.recipes.cli ...``), or
under a torchrun the user starts; rank 0 alone writes the log file and prints the summary.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import json
import logging
import os
import sys
from pathlib import Path

from torchrl_skills.utils.config import apply_overrides, config_to_dict, describe_config, json_safe
from torchrl_skills.utils.errors import MissingDependencyError

#: job name -> module under torchrl_skills.recipes
JOBS = {
    "env-tour": "env_tour",
    "collect-demos": "collect_demos",
    "pretrain-skills": "pretrain_skills",
    "finetune-skills": "finetune_skills",
    "train-bc": "train_bc",
    "skills-pipeline": "skills_pipeline",
    "skills-acting": "skills_acting",
    "study-shift": "study_shift",
    "pretrain-prise": "pretrain_prise",
    "finetune-prise": "finetune_prise",
    "task-prediction": "task_prediction",
    "eval": "evaluate",
    "verify": "verify",
}


#: the jobs that train under torchrun (DDP): one process group for the job, rank 0 writes
DDP_JOBS = ("pretrain-skills", "finetune-skills", "train-bc", "pretrain-prise", "finetune-prise")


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


#: The one vocabulary every job accepts (a job's own field names work too): what each job calls these concepts.
#: A name that maps to several fields sets all of them.
COMMON_ALIASES = {
    "skills-pipeline": {"log.run_dir": "run_dir", "log.backend": "log_backend",
                        "optim.num_threads": ("pretrain.num_threads", "finetune.num_threads",
                                              "prise_pretrain.num_threads", "prise_finetune.num_threads")},
    "study-shift": {"log.run_dir": "run_dir", "log.backend": "logger", "optim.num_threads": "threads"},
    "collect-demos": {"log.backend": "logger"},
    "eval": {"log.run_dir": "run_dir", "optim.num_threads": "num_threads"},
}


def resolve_aliases(job: str, overrides) -> list[str]:
    """``key=value`` overrides with the common vocabulary (``log.run_dir``, ``log.backend``, ``optim.num_threads``)
    rewritten to ``job``'s own field names.

    Examples:
        >>> resolve_aliases("study-shift", ["log.backend=csv", "seed=1"])
        ['logger=csv', 'seed=1']
        >>> resolve_aliases("train-bc", ["log.backend=csv"])
        ['log.backend=csv']
    """
    aliases = COMMON_ALIASES.get(job, {})
    out = []
    for o in overrides:
        key, sep, value = o.partition("=")
        target = aliases.get(key) if sep else None
        if target is None:
            out.append(o)
        else:
            out += [f"{t}={value}" for t in ((target,) if isinstance(target, str) else target)]
    return out


def make_config(job: str, preset: str = "cpu", overrides=()):
    """Build a job's config from a preset and ``key=value`` overrides (the common vocabulary of
    :data:`COMMON_ALIASES` included)."""
    module = load_job(job)
    if preset not in module.PRESETS:
        raise ValueError(f"job {job!r} has no preset {preset!r}; valid presets: {sorted(module.PRESETS)}")
    return apply_overrides(module.PRESETS[preset](), resolve_aliases(job, list(overrides)))


_FORMAT = "%(levelname)s %(name)s: %(message)s"


def run_log_path(cfg) -> Path | None:
    """Where a job's full log goes: ``<run dir>/torchrl-skills.log`` (``log.run_dir`` or ``run_dir``), or, for a
    job that writes a dataset (``out_dir``), ``<out_dir>.torchrl-skills.log`` beside it (a dataset directory holds
    only the dataset)."""
    for path in (("log", "run_dir"), ("run_dir",)):
        node = cfg
        for name in path:
            node = getattr(node, name, None)
        if isinstance(node, str) and node:
            return Path(node) / "torchrl-skills.log"
    out = getattr(cfg, "out_dir", None)
    if isinstance(out, str) and out:
        out = Path(out)
        return out.with_name(out.name + ".torchrl-skills.log")
    return None


@contextlib.contextmanager
def _run_log(cfg, job: str):
    """While a job runs: its DEBUG log (every epoch's metrics, ...) also goes to :func:`run_log_path`,
    the terminal keeps INFO (stage headers, evaluations, every N-th epoch), and log lines do not break tqdm bars."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    root = logging.getLogger()
    pkg = logging.getLogger("torchrl_skills")
    previous = pkg.level
    handler, restore = None, []
    path = run_log_path(cfg)
    from torchrl_skills.utils.distributed import is_main

    if not is_main():  # under torchrun: rank 0 writes the log file; the other ranks say only what goes wrong
        path = None
        pkg.setLevel(logging.WARNING)
    if path is not None and not path.parent.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            handler = logging.FileHandler(path)
        except OSError:  # the job itself reports an unusable run directory
            handler = None
    try:
        with logging_redirect_tqdm():
            if handler is not None:
                for h in root.handlers:  # the terminal keeps the root's level; the package logs DEBUG to the file
                    if h.level == logging.NOTSET:
                        restore.append(h)
                        h.setLevel(max(root.level, logging.INFO))
                handler.setLevel(logging.DEBUG)
                handler.setFormatter(logging.Formatter("%(asctime)s " + _FORMAT))
                root.addHandler(handler)
                pkg.setLevel(logging.DEBUG)
                logging.getLogger(__name__).info("%s: full log in %s", job, path)
            yield
    finally:
        for h in restore:
            h.setLevel(logging.NOTSET)
        if handler is not None:
            root.removeHandler(handler)
            handler.close()
        pkg.setLevel(previous)


def _print_jobs(indent: str = "") -> None:
    for name in available_jobs():
        print(f"{indent}{name:18s} {(load_job(name).__doc__ or '').strip().splitlines()[0]}")


def job_help(job: str, preset: str = "cpu") -> str:
    """What ``torchrl-skills <job> --help`` prints: the job, its presets, and every config field with its meaning
    and its value in ``preset`` (the field docs of :func:`~torchrl_skills.utils.config.field_docs`)."""
    module = load_job(job)
    doc = (module.__doc__ or "").strip()
    lines = [f"usage: torchrl-skills {job} [--preset {'|'.join(module.PRESETS)}] [--show] [-v] [key=value ...]", "",
             doc.split("\n\n")[0], "", "presets:"]
    for name, factory in module.PRESETS.items():
        first = (factory.__doc__ or "").strip().split("\n")[0]
        lines.append(f"  {name:8s} {first}")
    if preset not in module.PRESETS:
        preset = next(iter(module.PRESETS))
    lines += ["", f"config fields (values of --preset {preset}; override with key=value, lists as key=[a,b]):"]
    rows = describe_config(module.PRESETS[preset]())
    width = min(40, max(len(r[0]) for r in rows))
    for name, value, field_doc in rows:
        if value == "":  # a section
            lines.append(f"  {name}:" + (f"  ({field_doc})" if field_doc else ""))
            continue
        lines.append(f"    {name:{width}s} = {value}" + (f"\n    {'':{width}s}   {field_doc}" if field_doc else ""))
    example = next((r for r in rows if r[1] and isinstance(json.loads(r[1]), (int, float, str))
                    and not isinstance(json.loads(r[1]), bool)), None)
    if COMMON_ALIASES.get(job):
        lines += ["", "also accepted (the names the other jobs use): " + ", ".join(
            f"{k} -> {v if isinstance(v, str) else ' + '.join(v)}" for k, v in COMMON_ALIASES[job].items())]
    if getattr(module, "EXAMPLE", None):
        lines += ["", f"example: torchrl-skills {job} {module.EXAMPLE}"]
    elif example:
        lines += ["", f"example: torchrl-skills {job} --preset {preset} {example[0]}={json.loads(example[1])!s}"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchrl-skills", description=__doc__.split("\n")[0], add_help=False)
    parser.add_argument("job", nargs="?", help="job to run, or 'list'")
    parser.add_argument("-h", "--help", action="store_true", help="this help, or a job's fields with `<job> --help`")
    parser.add_argument("--preset", action="append", default=None, help="smoke | cpu | paper (default: cpu); once")
    parser.add_argument("--show", action="store_true", help="print the resolved config and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--nproc", type=int, default=1,
                        help=f"train in N processes (torchrun, DDP; jobs: {', '.join(DDP_JOBS)})")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. seed=1 (see <job> --help)")
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--add-checksums" in argv:  # verify's one flag (argparse would take it for an unknown option)
        argv = [a for a in argv if a != "--add-checksums"] + ["add_checksums=true"]
    args = parser.parse_intermixed_args(argv)
    presets = args.preset or ["cpu"]
    if len(presets) > 1:
        parser.error(f"--preset given {len(presets)} times ({', '.join(presets)}); give one preset and change fields "
                     "with key=value")
    args.preset = presets[0]
    if args.help or args.job is None:
        if args.job in (None, "list"):
            parser.print_help()
            print("\njobs (torchrl-skills <job> --help lists a job's fields):")
            _print_jobs("  ")
            return 0
        try:
            print(job_help(args.job, args.preset))
        except ValueError as err:
            parser.error(str(err))
        return 0
    if args.job == "verify":  # `torchrl-skills verify [--add-checksums] DIR [DIR ...]`: bare arguments are datasets
        bare = [o for o in args.overrides if "=" not in o]
        if bare:
            args.overrides = [o for o in args.overrides if "=" in o] + ["paths=[" + ",".join(bare) + "]"]
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format=_FORMAT)
    if args.job == "list":
        _print_jobs()
        return 0
    try:
        module = load_job(args.job)
        cfg = make_config(args.job, args.preset, args.overrides)
    except (ValueError, KeyError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    from torchrl_skills.utils import distributed

    if distributed.world_size() > 1 and args.job not in DDP_JOBS and not args.show:
        parser.error(f"{args.job} does not train under torchrun; the multi-process jobs are {list(DDP_JOBS)}")
    if args.nproc != 1 and not args.show:
        if args.job not in DDP_JOBS or args.nproc < 1:
            parser.error(f"--nproc {args.nproc}: multi-process training is for the jobs {list(DDP_JOBS)} and N >= 1 "
                         f"(got job {args.job!r})")
        if distributed.world_size() > 1:
            parser.error("--nproc: this process already runs under torchrun (WORLD_SIZE is set); drop --nproc")
        return distributed.launch(args.nproc, _without_nproc(argv if argv is not None else sys.argv[1:]))
    if args.show:
        print(json.dumps(config_to_dict(cfg), indent=2))
        if hasattr(module, "resolved"):  # values the run derives from the config (target env, eval tasks, ...);
            # on stderr, so that stdout stays the config's JSON
            print("resolved at run time: " + json.dumps(json_safe(module.resolved(cfg)), default=str), file=sys.stderr)
        return 0
    log_path = run_log_path(cfg)
    fresh_dir = log_path.parent if log_path is not None and not log_path.parent.exists() else None
    try:
        from torchrl_skills.training import check_config_devices

        check_config_devices(cfg)  # before any work: optim.device=cuda on a CPU machine is one line, not a traceback
        with _run_log(cfg, args.job):
            try:
                metrics = module.main(cfg)
            except BaseException:
                _remove_refused_run(fresh_dir)
                raise
        main_rank = distributed.is_main()
        distributed.shutdown()
        if not main_rank:  # under torchrun rank 0 prints the summary
            return 0
    except (ValueError, KeyError, TypeError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
            PermissionError, MissingDependencyError) as err:
        # Bad input (unknown task, malformed dataset, ...): the message says what and how to fix it.
        if args.verbose:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"torchrl-skills {args.job}: error: {msg} (rerun with -v for the traceback)", file=sys.stderr)
        return 2
    except OSError as err:
        if args.verbose or err.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES):
            raise
        print(f"torchrl-skills {args.job}: error: {err.strerror or err} (rerun with -v for the traceback)",
              file=sys.stderr)
        return 2
    print(format_summary(json_safe(metrics), run_log_path(cfg)))
    return 0


def _remove_refused_run(run_dir: Path | None) -> None:
    """A run directory this invocation created and that holds no checkpoint or dataset yet is removed when the
    job fails, so a refused run (a bad config, a missing pretrained run) leaves nothing behind."""
    import shutil

    if run_dir is None or not run_dir.is_dir():
        return
    kept = [p for p in run_dir.rglob("*") if p.is_file() and p.name not in ("config.json", "torchrl-skills.log", ".lock")]
    if not kept:
        shutil.rmtree(run_dir, ignore_errors=True)


def _without_nproc(argv) -> list[str]:
    """``argv`` without its ``--nproc N`` / ``--nproc=N``.

    Examples:
        >>> _without_nproc(["train-bc", "--nproc", "2", "seed=1", "--nproc=3"])
        ['train-bc', 'seed=1']
    """
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


#: a summary longer than this (indented) is printed on one line, the indented form saved beside the run's log
SUMMARY_MAX_LINES = 60


def format_summary(metrics, log_path: Path | None = None) -> str:
    """The job's summary for the terminal. Short: indented JSON. Long: the indented form goes to ``summary.json``
    beside the run's log, and the terminal gets the job's results table and output paths when it has them (the
    ``"table"`` text and ``"outputs"`` of skills-pipeline and skills-acting), else the summary as one line of JSON,
    so a big job does not flood the terminal. Every JSON printed or written is valid (NaN → null).

    Examples:
        >>> format_summary({"a": 1}).splitlines()
        ['{', '  "a": 1', '}']
        >>> len(format_summary({str(i): i for i in range(100)}).splitlines())
        1
        >>> print(format_summary({"table": "method  success", "outputs": {"results.md": "runs/x/results.md"},
        ...                       **{str(i): i for i in range(100)}}))
        method  success
        <BLANKLINE>
        results.md: runs/x/results.md
    """
    pretty = json.dumps(metrics, indent=2, default=str, allow_nan=False)
    if pretty.count("\n") < SUMMARY_MAX_LINES:
        return pretty
    saved = None
    if log_path is not None and log_path.parent.is_dir():
        saved = log_path.with_name("summary.json")
        tmp = saved.with_name(saved.name + ".tmp")
        tmp.write_text(pretty + "\n")
        os.replace(tmp, saved)
        logging.getLogger(__name__).info("summary (%d lines indented) in %s", pretty.count("\n") + 1, saved)
    if isinstance(metrics, dict) and isinstance(metrics.get("table"), str) and metrics["table"]:
        lines = [metrics["table"], ""]
        lines += [f"{name}: {path}" for name, path in (metrics.get("outputs") or {}).items()]
        if saved is not None:
            lines.append(f"summary: {saved}")
        return "\n".join(lines)
    return json.dumps(metrics, default=str, allow_nan=False)


if __name__ == "__main__":
    sys.exit(main())
