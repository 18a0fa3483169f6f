"""Paper A's figures as PNGs (matplotlib, Agg backend): success-vs-epoch curves and skill segmentations.

* :func:`plot_success_curve` — Figure 1: success rate against finetuning epoch, one line per method (mean over
  tasks and seeds) with a band of ±1 std across seeds.
* :func:`plot_skill_segmentation` — Figure 2: per demo, a coloured band of the skill index (argmax q(k_t)) over
  time, with the skill integer written on each segment and, optionally, the frames where the skill changes above.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, Figures 1 and 2.

Examples:
    >>> import tempfile, os
    >>> d = tempfile.mkdtemp()
    >>> p = plot_skill_segmentation([[0, 0, 2, 2, 1]], os.path.join(d, "seg.png"), num_skills=3)
    >>> p.name
    'seg.png'
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from torchrl_skills.evaluation.metrics import ResultsTable, skill_segments

__all__ = ["plot_success_curve", "plot_skill_segmentation"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    os.replace(tmp, path)
    return path


def _finish_success_axes(plt, fig, ax, path, title: str) -> Path:
    """A success-rate axes' limits, title, grid and legend; saves the figure to ``path`` and closes it."""
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def plot_success_curve(
    results: ResultsTable | Mapping[str, Mapping[int, Mapping[int, float]]],
    path: str | os.PathLike,
    *,
    methods: Sequence[str] | None = None,
    title: str = "Success rate vs finetuning epoch",
) -> Path:
    """Figure 1: success against finetuning epoch, mean over tasks and seeds, shaded ±1 std across seeds.

    Args:
        results: a :class:`ResultsTable`, or ``{method: {epoch: {seed: success averaged over tasks}}}``.
        path: the PNG to write.

    Keyword Args:
        methods: which methods to draw (default: all).
        title: the axes title.

    Returns:
        The written path.
    """
    if isinstance(results, ResultsTable):
        names = methods or results.methods()
        curves = {m: results.curve(m) for m in names}
    else:
        names = methods or list(results)
        curves = {m: results[m] for m in names}
    if not curves:
        raise ValueError("plot_success_curve: nothing to plot (no methods)")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m in names:
        curve = curves[m]
        epochs = sorted(curve)
        if not epochs:
            continue
        means = np.array([np.mean(list(curve[e].values())) for e in epochs])
        stds = np.array([np.std(list(curve[e].values())) for e in epochs])
        ax.plot(epochs, means, marker="o", ms=3, label=m)
        ax.fill_between(epochs, np.clip(means - stds, 0, 1), np.clip(means + stds, 0, 1), alpha=0.2)
    ax.set_xlabel("finetuning epoch")
    ax.set_ylabel("success rate")
    return _finish_success_axes(plt, fig, ax, path, title)


def plot_demo_curve(
    curves: Mapping[str, Mapping[int, Sequence[float]]],
    path: str | os.PathLike,
    *,
    title: str = "Held-out tasks: success vs finetuning demos",
) -> Path:
    """The demo-count curve: success against the number of finetuning demos per task, one line per method, with
    its 95 % interval as error bars.

    Args:
        curves: ``{method: {demos: (mean, low, high)}}``.
        path: the PNG to write.

    Returns:
        The written path.
    """
    if not curves:
        raise ValueError("plot_demo_curve: nothing to plot (no methods)")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for i, (m, curve) in enumerate(curves.items()):
        ns = sorted(curve)
        mean = np.array([curve[n][0] for n in ns], dtype=float)
        lo = np.array([curve[n][1] for n in ns], dtype=float)
        hi = np.array([curve[n][2] for n in ns], dtype=float)
        x = np.array(ns, dtype=float) * (1 + 0.03 * (i - (len(curves) - 1) / 2))  # side by side on the log axis
        ax.errorbar(x, mean, yerr=[np.clip(mean - lo, 0, None), np.clip(hi - mean, 0, None)], marker="o", ms=3,
                    capsize=2, label=m)
    ax.set_xscale("log")
    all_ns = sorted({n for c in curves.values() for n in c})
    ax.set_xticks(all_ns, [str(n) for n in all_ns])
    ax.set_xlabel("finetuning demos per held-out task")
    ax.set_ylabel("success rate (95% CI)")
    return _finish_success_axes(plt, fig, ax, path, title)


def plot_skill_segmentation(
    sequences: Sequence[Sequence[int]],
    path: str | os.PathLike,
    *,
    frames: Sequence[np.ndarray] | None = None,
    titles: Sequence[str] | None = None,
    num_skills: int | None = None,
    max_frames: int = 6,
    phases: Sequence[Sequence[int]] | None = None,
    phase_names: Sequence[str] | Mapping[int, str] | None = None,
) -> Path:
    """Figure 2: one coloured band of skill indices over time per demo, optionally with change-point frames.

    Args:
        sequences: per demo, the skill index at each valid step (e.g. argmax of q(k_t)).
        path: the PNG to write.

    Keyword Args:
        frames: per demo, uint8 [T, H, W, C] (or [T, C, H, W]) frames; the ones where the skill changes (at most
            ``max_frames``, evenly thinned) are drawn above the band.
        titles: per demo, a title (e.g. the task name).
        num_skills: K, so colours are stable across figures (default: largest index + 1).
        max_frames: most frames drawn per demo.
        phases: per demo, the ground-truth phase at each step (e.g. the scripted expert's reach / grasp / lift),
            as long as its skill sequence; drawn as a thin strip along the bottom of the skill band, in a separate
            palette with a legend, so the figure shows the skills above the ground truth.
        phase_names: names of the phases for the legend, indexed by phase integer (a sequence, or a mapping
            ``{phase: name}``); without it the legend says ``phase <i>``.

    Returns:
        The written path.

    Raises:
        ValueError: no sequences, ``frames`` / ``titles`` / ``phases`` of another length, or a demo whose phases
            are not as long as its skills.

    Examples:
        >>> import tempfile, os
        >>> p = plot_skill_segmentation([[0, 0, 2, 2, 1]], os.path.join(tempfile.mkdtemp(), "seg.png"),
        ...                             phases=[[0, 0, 1, 1, 2]], phase_names=["reach", "grasp", "lift"])
        >>> p.suffix
        '.png'
    """
    seqs = [np.asarray(s.tolist() if hasattr(s, "tolist") else s, dtype=np.int64) for s in sequences]
    if not seqs:
        raise ValueError("plot_skill_segmentation needs at least one sequence")
    for name, other in (("frames", frames), ("titles", titles), ("phases", phases)):
        if other is not None and len(other) != len(seqs):
            raise ValueError(f"plot_skill_segmentation: {len(seqs)} sequences but {len(other)} {name}")
    phase_seqs = None
    if phases is not None:
        phase_seqs = [np.asarray(p.tolist() if hasattr(p, "tolist") else p, dtype=np.int64) for p in phases]
        for i, (s, p) in enumerate(zip(seqs, phase_seqs)):
            if p.shape != s.shape:
                got = f"{p.size} phases" if p.ndim == 1 else f"phases of shape {p.shape}"
                raise ValueError(
                    f"plot_skill_segmentation: episode {i} has {s.size} skill steps but {got}; "
                    "pass one phase per skill step"
                )
    k = num_skills if num_skills is not None else int(max(s.max() for s in seqs if s.size)) + 1
    plt = _pyplot()
    from matplotlib.patches import Patch

    max_phase = max((int(p.max()) for p in phase_seqs if p.size), default=0) if phase_seqs is not None else 0
    phase_cmap = plt.get_cmap("Set2" if max_phase < 8 else "tab20b")  # a palette unlike the skills' tab10/tab20
    cmap = plt.get_cmap("tab20" if k > 10 else "tab10")
    with_frames = frames is not None
    with_phases = phase_seqs is not None
    rows = len(seqs) * (2 if with_frames else 1)
    band = 1.0 if with_phases else 0.8  # with phases, the band axes holds the skill strip above a phase strip
    ratios = ([2.2, band] if with_frames else [band]) * len(seqs)
    fig, axes = plt.subplots(rows, 1, figsize=(8, sum(ratios) * 1.2 + 0.6 * len(seqs)),
                             gridspec_kw={"height_ratios": ratios}, squeeze=False)
    axes = axes[:, 0]
    from torchrl_skills.evaluation.rollout import frames_to_uint8_hwc

    for i, seq in enumerate(seqs):
        band_ax = axes[2 * i + 1] if with_frames else axes[i]
        runs = skill_segments(seq)
        skill_bottom = _PHASE_TOP + 0.06 if with_phases else 0.0
        for skill, start, end in runs:
            band_ax.axvspan(start, end, ymin=skill_bottom, color=cmap(skill % cmap.N), lw=0)
            band_ax.text((start + end) / 2, (1 + skill_bottom) / 2, str(skill), ha="center", va="center", fontsize=8)
        band_ax.set_xlim(0, len(seq))
        band_ax.set_ylim(0, 1)
        band_ax.set_yticks([])
        band_ax.set_xlabel("step", fontsize=7)
        band_ax.tick_params(labelsize=7)
        if with_phases:
            _draw_phase_strip(band_ax, phase_seqs[i], phase_cmap, skill_bottom)
        title = titles[i] if titles is not None else f"demo {i}"
        if with_frames:
            img_ax = axes[2 * i]
            arr = frames_to_uint8_hwc(frames[i])
            starts = [start for _, start, _ in runs]
            if len(starts) > max_frames:
                starts = [starts[j] for j in np.linspace(0, len(starts) - 1, max_frames).round().astype(int)]
            starts = [min(s, len(arr) - 1) for s in starts]
            img_ax.imshow(np.concatenate([arr[s] for s in starts], axis=1))
            img_ax.set_xticks([(j + 0.5) * arr.shape[2] for j in range(len(starts))])
            img_ax.set_xticklabels([f"t={s}" for s in starts], fontsize=7)
            img_ax.set_yticks([])
            img_ax.set_title(title, fontsize=9)
        else:
            band_ax.set_title(title, fontsize=9)
    if with_phases:
        used = sorted({int(v) for p in phase_seqs for v in p.tolist()})
        names = phase_names if phase_names is not None else {}
        handles = [
            Patch(color=phase_cmap(v % phase_cmap.N), label=_phase_label(v, names)) for v in used
        ]
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=7,
                   title="expert phase", title_fontsize=7, frameon=False, bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.06 if with_phases else 0, 1, 1))
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def _phase_label(phase: int, names) -> str:
    if isinstance(names, Mapping):
        return str(names.get(phase, f"phase {phase}"))
    return str(names[phase]) if 0 <= phase < len(names) else f"phase {phase}"


#: Top of the phase strip, as a fraction of the band axes' height (the skill strip starts a little above it).
_PHASE_TOP = 0.26


def _draw_phase_strip(ax, phases: np.ndarray, cmap, skill_bottom: float) -> None:
    """The ground-truth phases as a thin strip along the bottom of the skill band ``ax`` (same step axis)."""
    for phase, start, end in skill_segments(phases):
        ax.axvspan(start, end, ymax=_PHASE_TOP, color=cmap(phase % cmap.N), lw=0)
    ax.axhspan(_PHASE_TOP, skill_bottom, color="white", lw=0)
    ax.set_yticks([_PHASE_TOP / 2, (1 + skill_bottom) / 2])
    ax.set_yticklabels(["phase", "skill"], fontsize=7)
