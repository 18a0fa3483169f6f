"""Per-episode behaviour variations of the scripted experts: a "multi-operator" demo source.

A scripted expert run with the default :class:`ExpertVariation` always behaves the same way (up to
the scene). Real demonstration sets (robomimic's MH, LIBERO) come from several human operators,
each with a style: some approach from high above and move slowly, some rush in low, some hesitate.
:class:`ExpertVariation` holds the knobs that make one such style, and :func:`sample_variation`
draws one per episode from a seed: first a discrete operator *style* (a behaviour mode), then
small jitters of its continuous knobs. A dataset collected with ``variation="diverse"`` therefore
has several behaviour modes, not just i.i.d. action noise.

Reference:
    Zhao et al., "What Makes Representation Learning from Videos Hard for Control?" (suboptimal /
    diverse behaviour shift); Mandlekar et al., "What Matters in Learning from Offline Human
    Demonstrations for Robot Manipulation" (robomimic MH operator-quality splits).

Examples:
    >>> v = sample_variation(3)
    >>> v == sample_variation(3)
    True
    >>> v.style in OPERATOR_STYLES
    True
    >>> ExpertVariation().style
    'default'
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

__all__ = ["ExpertVariation", "OPERATOR_STYLES", "sample_variation", "resolve_variation"]


@dataclass(frozen=True)
class ExpertVariation:
    """The behaviour knobs of one scripted "operator" (one episode).

    Keyword Args:
        style: name of the operator style this variation was drawn from ("default" for the plain expert).
        approach_height: height (m) above the grasp point where the gripper first goes before descending.
        gain: proportional gain of the position servo (action = clip(gain * error)); higher is faster.
        max_speed: cap on the arm action magnitude (fraction of the controller's ±0.05 m per step).
        grasp_offset: world-frame offset (m, xyz) added to the grasp point (off-centre grasps).
        carry_height: extra height (m) added to the task's carry height.
        pause_prob: probability of pausing at each phase change.
        pause_steps: (min, max) length of a pause, in steps (the arm holds still, the gripper keeps its state).
        grasp_steps: number of steps the gripper is closed before lifting.
        wobble: std (fraction of full action) of a smooth (AR(1)) perturbation added while moving freely;
            it models an unsteady hand, distinct from white noise.
    """

    style: str = "default"
    approach_height: float = 0.10
    gain: float = 10.0
    max_speed: float = 1.0
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    carry_height: float = 0.0
    pause_prob: float = 0.0
    pause_steps: tuple[int, int] = (0, 0)
    grasp_steps: int = 12
    wobble: float = 0.0

    def __post_init__(self):
        if not self.gain > 0:
            raise ValueError(f"ExpertVariation.gain must be > 0, got {self.gain}")
        if not 0 < self.max_speed <= 1:
            raise ValueError(f"ExpertVariation.max_speed must be in (0, 1], got {self.max_speed}")
        if not 0 <= self.pause_prob <= 1:
            raise ValueError(f"ExpertVariation.pause_prob must be in [0, 1], got {self.pause_prob}")
        if len(self.grasp_offset) != 3:
            raise ValueError(f"ExpertVariation.grasp_offset must have 3 entries (x, y, z), got {self.grasp_offset}")
        if len(self.pause_steps) != 2 or self.pause_steps[0] > self.pause_steps[1] or self.pause_steps[0] < 0:
            raise ValueError(f"ExpertVariation.pause_steps must be (min, max) with 0 <= min <= max, got {self.pause_steps}")
        if self.approach_height < 0.02:
            raise ValueError(f"ExpertVariation.approach_height must be >= 0.02 m, got {self.approach_height}")
        if self.grasp_steps < 1:
            raise ValueError(f"ExpertVariation.grasp_steps must be >= 1, got {self.grasp_steps}")
        if self.wobble < 0:
            raise ValueError(f"ExpertVariation.wobble must be >= 0, got {self.wobble}")

    def to_dict(self) -> dict:
        """A JSON-friendly dict (for dataset metadata)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class _Style:
    """Ranges of one operator style; each knob is drawn uniformly in its (low, high) range."""

    approach_height: tuple[float, float]
    gain: tuple[float, float]
    max_speed: tuple[float, float]
    grasp_offset_xy: float
    grasp_offset_z: tuple[float, float]
    carry_height: tuple[float, float]
    pause_prob: float
    pause_steps: tuple[int, int]
    grasp_steps: tuple[int, int]
    wobble: float


#: The discrete operator styles (behaviour modes) of a "diverse" dataset.
OPERATOR_STYLES: Mapping[str, _Style] = {
    # slow, high approach, long grasp, occasional short pauses
    "careful": _Style((0.14, 0.18), (5.0, 7.0), (0.5, 0.7), 0.003, (0.0, 0.005), (0.03, 0.06), 0.25, (3, 8), (14, 18), 0.0),
    # fast, low approach, short grasp, never pauses
    "hasty": _Style((0.05, 0.07), (14.0, 18.0), (0.9, 1.0), 0.006, (-0.005, 0.0), (-0.02, 0.0), 0.0, (0, 0), (9, 11), 0.0),
    # average speed, frequent long pauses (looks around before each move)
    "hesitant": _Style((0.09, 0.12), (8.0, 11.0), (0.7, 0.9), 0.004, (0.0, 0.005), (0.0, 0.03), 0.7, (8, 20), (12, 15), 0.0),
    # average speed, off-centre grasps and an unsteady hand
    "sloppy": _Style((0.08, 0.12), (9.0, 12.0), (0.8, 1.0), 0.010, (-0.003, 0.008), (0.0, 0.04), 0.1, (2, 6), (10, 14), 0.15),
}


def sample_variation(seed: int | np.random.Generator, styles: Sequence[str] | None = None) -> ExpertVariation:
    """Draw one operator: a style uniformly from ``styles``, then its knobs within the style's ranges.

    Args:
        seed: an int seed or a NumPy Generator (the same seed always gives the same variation).
        styles: names from :data:`OPERATOR_STYLES` to draw from (default: all of them).

    Raises:
        ValueError: an unknown style name.
    """
    names = list(styles) if styles is not None else list(OPERATOR_STYLES)
    unknown = [n for n in names if n not in OPERATOR_STYLES]
    if unknown or not names:
        raise ValueError(f"unknown operator style(s) {unknown or names}; valid: {sorted(OPERATOR_STYLES)}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    name = names[int(rng.integers(len(names)))]
    s = OPERATOR_STYLES[name]

    def u(lo_hi):
        return float(rng.uniform(*lo_hi))

    xy = rng.uniform(-s.grasp_offset_xy, s.grasp_offset_xy, size=2)
    lo, hi = s.grasp_steps
    return ExpertVariation(
        style=name,
        approach_height=u(s.approach_height),
        gain=u(s.gain),
        max_speed=u(s.max_speed),
        grasp_offset=(float(xy[0]), float(xy[1]), u(s.grasp_offset_z)),
        carry_height=u(s.carry_height),
        pause_prob=s.pause_prob,
        pause_steps=s.pause_steps,
        grasp_steps=int(rng.integers(lo, hi + 1)),
        wobble=s.wobble,
    )


def resolve_variation(variation, seed: int) -> ExpertVariation:
    """Turn a user's ``variation`` argument into an :class:`ExpertVariation`.

    ``None`` or ``"default"``: the plain expert. ``"diverse"``: :func:`sample_variation` over all styles.
    A style name (e.g. ``"careful"``): a variation of that style. An :class:`ExpertVariation`: itself.

    Raises:
        ValueError: an unknown string. TypeError: another type.
    """
    if variation is None or variation == "default":
        return ExpertVariation()
    if isinstance(variation, ExpertVariation):
        return variation
    if isinstance(variation, str):
        if variation == "diverse":
            return sample_variation(seed)
        if variation in OPERATOR_STYLES:
            return sample_variation(seed, styles=[variation])
        raise ValueError(
            f"unknown variation {variation!r}; expected None, 'default', 'diverse', a style in "
            f"{sorted(OPERATOR_STYLES)} or an ExpertVariation"
        )
    raise TypeError(f"variation must be None, a str or an ExpertVariation, got {type(variation).__name__}")
