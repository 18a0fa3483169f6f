"""Tour the simulators: build each env, roll out its scripted expert (or random actions), save frame strips.

``torchrl-skills env-tour --preset cpu`` builds robosuite Lift and PickPlaceCan (and a MetaWorld task when
``torchrl_skills.envs.metaworld`` is installed), runs ``steps`` steps of the task's scripted expert from
``torchrl_skills.envs.experts`` (random actions where a task has none, or with ``policy=random``), and
writes ``<run_dir>/<suite>_<task>.png`` (``_yaw<deg>`` / ``_color`` added when a shift knob is on, so a
shifted tour keeps the unshifted strips): one row per camera, labelled with the camera and the step of each frame,
``frames`` frames evenly spaced over the rollout. It reports steps/s, whether the task was solved, and the strip paths. Shift knobs can be turned
on to see them: ``camera_yaw=20`` orbits the main camera, ``color_shift=true`` recolours the task objects.
"""
from __future__ import annotations

import importlib.util
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchrl_skills import keys
from torchrl_skills.utils import make_logger, progress, save_config, seed_everything

log = logging.getLogger(__name__)


@dataclass
class TourLogConfig:
    """Where the tour writes and how it logs."""

    run_dir: str = "runs/env_tour"
    """Run directory: config.json, the PNG strips, logs."""
    backend: str = "wandb"
    """Logger: "wandb" (offline unless WANDB_MODE=online), "csv" or "none"."""

    def __post_init__(self):
        if self.backend not in ("wandb", "csv", "none"):
            raise ValueError(f"log.backend must be 'wandb', 'csv' or 'none', got {self.backend!r}")


@dataclass
class EnvTourConfig:
    """env-tour: which envs to build, how long to roll out, what to draw."""

    tasks: list[str] = field(default_factory=lambda: ["robosuite/Lift", "robosuite/PickPlaceCan", "metaworld/pick-place-v3"])
    """Registry names (torchrl_skills.envs.registry); MetaWorld ones are skipped when MetaWorld is unavailable."""
    robot: str = "Panda"
    """robosuite robot (Panda, Sawyer, IIWA, Jaco, Kinova3, UR5e)."""
    cameras: list[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    """robosuite cameras (MetaWorld tasks use their env's default camera)."""
    image_size: int = 84
    """Square render size in pixels."""
    steps: int = 200
    """Steps rolled out per env (stops early when an episode ends); the PickPlaceCan expert needs about 185."""
    frames: int = 8
    """Frames per PNG strip, evenly spaced over the rollout."""
    policy: str = "expert"
    """"expert" (the task's scripted expert, random where there is none) or "random"."""
    camera_yaw: float = 0.0
    """Orbit the main camera (robosuite: the first non-wrist camera; MetaWorld: corner) by this many degrees
    (0 = no camera shift)."""
    color_shift: bool = False
    """Recolour the task objects (registry TaskSpec.objects) with random colours."""
    seed: int = 0
    """Seed of the envs, the expert and the random actions."""
    log: TourLogConfig = field(default_factory=TourLogConfig)
    """Run directory and logger."""

    def __post_init__(self):
        if not self.tasks:
            raise ValueError("tasks must name at least one registry task, e.g. tasks=[robosuite/Lift]")
        if self.steps <= 0:
            raise ValueError(f"steps must be > 0, got {self.steps}")
        if not 1 <= self.frames <= self.steps:
            raise ValueError(f"frames must be in [1, steps={self.steps}], got {self.frames}")
        if self.image_size <= 0:
            raise ValueError(f"image_size must be > 0, got {self.image_size}")
        if self.policy not in ("expert", "random"):
            raise ValueError(f"policy must be 'expert' or 'random', got {self.policy!r}")


def smoke() -> EnvTourConfig:
    """Seconds: Lift only, one 32 px camera, 12 steps, no logger."""
    return EnvTourConfig(tasks=["robosuite/Lift"], cameras=["agentview"], image_size=32, steps=12, frames=4,
                         log=TourLogConfig(run_dir="runs/env_tour_smoke", backend="none"))


def cpu() -> EnvTourConfig:
    """A few minutes on 2 CPU cores: Lift, PickPlaceCan and MetaWorld pick-place at 84 px, 200 steps each."""
    return EnvTourConfig()


def paper() -> EnvTourConfig:
    """Full episodes at 128 px, both shift knobs on."""
    return EnvTourConfig(image_size=128, steps=400, frames=10, camera_yaw=10.0, color_shift=True,
                         log=TourLogConfig(run_dir="runs/env_tour_paper"))


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def _available(task: str) -> str | None:
    """Why a task cannot be built here, or None."""
    if task.startswith("metaworld/"):
        if importlib.util.find_spec("metaworld") is None:
            return "metaworld is not installed"
        if importlib.util.find_spec("torchrl_skills.envs.metaworld") is None:
            return "torchrl_skills.envs.metaworld is not available"
    return None


def build_env(cfg: EnvTourConfig, task: str):
    """The registry env of ``task`` with the tour's cameras, size, seed and shift knobs."""
    from torchrl_skills.envs.registry import get_task, make_env
    from torchrl_skills.envs.shifts import CameraOrbit, ColorRandomizer

    spec = get_task(task)
    kwargs = dict(image_size=cfg.image_size, seed=cfg.seed)
    if spec.suite == "robosuite":
        kwargs.update(robot=cfg.robot, cameras=tuple(cfg.cameras))
        main = next((c for c in cfg.cameras if "eye_in_hand" not in c), None)
    else:  # MetaWorld: its env's default camera (corner) is the one orbited
        main = "corner"
    if cfg.camera_yaw and main is not None:
        kwargs["camera_shift"] = CameraOrbit(main, yaw=cfg.camera_yaw)
    if cfg.color_shift and spec.objects:
        kwargs["color_shift"] = ColorRandomizer(bodies=list(spec.objects))
    return make_env(task, **kwargs)


def make_policy(cfg: EnvTourConfig, env):
    """The task's scripted expert, or None (random actions) when there is none or ``policy=random``."""
    if cfg.policy == "random":
        return None, "random"
    try:
        from torchrl_skills.envs.experts import make_expert
    except ImportError as err:
        log.info("no scripted experts available (%s): random actions", err)
        return None, "random"
    try:
        return make_expert(env, seed=cfg.seed), "expert"
    except (ValueError, TypeError) as err:
        log.info("%s: %s; random actions", getattr(env, "task", "env"), err)
        return None, "random"


#: height of the label band above each camera row of a strip (camera name, then the step of each column)
LABEL_HEIGHT = 22


def frame_strip(images: list[torch.Tensor], frames: int, labels: list[str] | None = None) -> np.ndarray:
    """Rows = cameras, columns = ``frames`` evenly spaced steps; uint8 HWC.

    With ``labels`` (one per camera), each row gets a band of :data:`LABEL_HEIGHT` pixels above it naming the camera
    and the step of every column.

    Args:
        images: per camera, a ``(T, 3, H, W)`` uint8 tensor.
        frames: columns.
        labels: camera names, or None for bare frames.

    Examples:
        >>> strip = frame_strip([torch.zeros(10, 3, 8, 8, dtype=torch.uint8)] * 2, frames=4)
        >>> strip.shape, strip.dtype
        ((16, 32, 3), dtype('uint8'))
        >>> frame_strip([torch.zeros(10, 3, 8, 8, dtype=torch.uint8)] * 2, 4, labels=["a", "b"]).shape
        (60, 32, 3)
    """
    rows = []
    for r, video in enumerate(images):
        idx = np.linspace(0, video.shape[0] - 1, frames).round().astype(int)
        row = np.concatenate([video[i].permute(1, 2, 0).cpu().numpy() for i in idx], axis=1)
        if labels is not None:
            rows.append(_label_band(row.shape[1], video.shape[-1], labels[r], idx))
        rows.append(row)
    return np.concatenate(rows, axis=0)


def _label_band(width: int, frame_width: int, camera: str, steps) -> np.ndarray:
    from PIL import Image, ImageDraw

    band = Image.new("RGB", (width, LABEL_HEIGHT), (255, 255, 255))
    draw = ImageDraw.Draw(band)
    draw.text((2, 0), camera, fill=(0, 0, 0))
    for c, step in enumerate(steps):
        draw.text((c * frame_width + 2, 10), f"t={int(step)}", fill=(90, 90, 90))
    return np.asarray(band, dtype=np.uint8)


def strip_name(cfg: EnvTourConfig, task: str) -> str:
    """``<suite>_<task>[_yaw<deg>][_color].png``: a shifted tour does not overwrite the unshifted one.

    Examples:
        >>> strip_name(EnvTourConfig(camera_yaw=20, color_shift=True), "robosuite/Lift")
        'robosuite_Lift_yaw20_color.png'
    """
    name = task.replace("/", "_")
    if cfg.camera_yaw:
        name += f"_yaw{cfg.camera_yaw:g}"
    if cfg.color_shift:
        name += "_color"
    return name + ".png"


def _write_png(path: Path, image: np.ndarray) -> None:
    import imageio.v2 as imageio

    tmp = path.with_name(path.stem + ".tmp.png")
    imageio.imwrite(tmp, image)
    os.replace(tmp, path)


def tour_one(cfg: EnvTourConfig, task: str, run_dir: Path) -> dict:
    """Build, roll out and draw one env; returns its figures."""
    env = build_env(cfg, task)
    try:
        policy, kind = make_policy(cfg, env)
        if policy is None:
            torch.manual_seed(cfg.seed)
        env.reset()
        t0 = time.perf_counter()
        rollout = env.rollout(cfg.steps, policy=policy, break_when_any_done=True)
        elapsed = time.perf_counter() - t0
        steps = int(rollout.shape[0])
        image_keys = [k for k in rollout.keys(True, True) if isinstance(k, tuple) and k[0] == keys.OBSERVATION
                      and rollout[k].dtype == torch.uint8 and rollout[k].ndim == 4]
        out = {
            "policy": kind,
            "steps": steps,
            "steps_per_s": steps / elapsed,
            "success": bool(rollout["next", keys.SUCCESS].any()),
            "language_instruction": str(rollout[0][keys.LANGUAGE]),
        }
        if image_keys:
            path = run_dir / strip_name(cfg, task)
            keys_sorted = sorted(image_keys)
            cams = {v: c for c, v in getattr(env, "image_keys", {}).items()}  # key -> camera name
            labels = [cams.get(k, k[-1] if isinstance(k, tuple) else str(k)) for k in keys_sorted]
            _write_png(path, frame_strip([rollout[k] for k in keys_sorted], min(cfg.frames, steps), labels))
            out["strip"] = str(path)
        return out
    finally:
        env.close()


def main(cfg: EnvTourConfig) -> dict:
    """Run the tour; returns ``{task: {policy, steps, steps_per_s, success, strip} | {skipped}}``."""
    seed_everything(cfg.seed)
    run_dir = Path(cfg.log.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / "config.json")
    logger = make_logger(cfg.log.backend, run_dir, "env-tour")
    results: dict[str, dict] = {}
    bar = progress(cfg.tasks, desc="env-tour")
    for i, task in enumerate(bar):
        reason = _available(task)
        if reason is not None:
            log.info("skipping %s: %s", task, reason)
            results[task] = {"skipped": reason}
            continue
        res = tour_one(cfg, task, run_dir)
        results[task] = res
        bar.set_postfix(task=task, steps_per_s=f"{res['steps_per_s']:.1f}")
        log.info("%s: %d steps at %.1f steps/s (%s), success=%s", task, res["steps"], res["steps_per_s"], res["policy"], res["success"])
        logger.log_scalar(f"{task}/steps_per_s", res["steps_per_s"], step=i)
        logger.log_scalar(f"{task}/success", float(res["success"]), step=i)
    return results
