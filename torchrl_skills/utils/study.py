"""The pieces of Paper B's distribution-shift study: cells, resumable sweeps, BC training, evaluation, tables, plots.

The study (``torchrl-skills study-shift``) sweeps one shift over its magnitudes. For every
(magnitude, objective) it pretrains an encoder; for every (mode, number of demos) it trains ``num_seeds``
BC policies, keeps the ``keep_seeds`` with the lowest held-out action MSE (offline selection) and evaluates
them in the target env. One such training setting is a :class:`Cell`; its result is written atomically to
``<run_dir>/cells/<cell_id>.json``, so a killed sweep resumes where it stopped (:class:`CellStore`,
:func:`run_cells`).

This module never imports a simulator: envs come in as factories (callables returning a TorchRL env).

Reference:
    Zhao, Karamcheti, Kollar, Finn, Liang, "What Makes Representation Learning from Videos Hard for
    Control?", §3-§4 and Appendix A.

Examples:
    >>> import tempfile
    >>> store = CellStore(tempfile.mkdtemp())
    >>> cells = [Cell("shift-1", "vae", "frozen", 5), Cell("shift-1", "vae", "lpft", 5)]
    >>> cells[0].cell_id
    'shift-1__vae__frozen__n5'
    >>> records, stats = run_cells(cells, lambda c: {"success_mean": 0.5}, store)
    >>> stats
    {'run': 2, 'skipped': 0}
    >>> records, stats = run_cells(cells, lambda c: {"success_mean": 0.5}, store)
    >>> stats
    {'run': 0, 'skipped': 2}
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_skills.utils.run import progress

__all__ = [
    "Cell",
    "CellStore",
    "run_cells",
    "mean_se",
    "aggregate_results",
    "write_csv",
    "plot_shift_results",
    "REFERENCE_MAGNITUDE",
    "OBJECTIVES",
    "REFERENCES",
    "MODES",
    "load_steps",
    "encode_frames",
    "make_pretraining_loss",
    "pretrain_encoder",
    "train_bc_policy",
    "StandardizedHead",
    "UnbatchedImages",
    "make_eval_policy",
    "evaluate_policy",
    "BCSettings",
    "StudyContext",
    "run_study_cell",
]

log = logging.getLogger(__name__)

#: The magnitude label of reference cells (oracle state, random CNN), which do not depend on the shift.
REFERENCE_MAGNITUDE = "reference"

_SAFE = re.compile(r"[^A-Za-z0-9_.+-]+")


@dataclass(frozen=True)
class Cell:
    """One training setting of the study: its seeds are trained, selected and evaluated together.

    Args:
        magnitude: the shift magnitude's label (e.g. ``"in-dist"``, ``"shift-2"``), or
            :data:`REFERENCE_MAGNITUDE` for the reference policies.
        objective: the pretraining objective (``"vae"``, ``"fp"``, ``"fp_action"``, ``"tcn"``), or a reference
            (``"state"``: BC on the ground-truth state; ``"random_cnn"``: BC through a randomly initialised CNN).
        mode: the adaptation mode (``"frozen"``, ``"lpft"``, ``"finetune"``; references use ``"scratch"``).
        num_demos: the number of downstream demonstrations.
    """

    magnitude: str
    objective: str
    mode: str
    num_demos: int

    @property
    def cell_id(self) -> str:
        """A file-name-safe id, unique per cell."""
        parts = [self.magnitude, self.objective, self.mode, f"n{self.num_demos}"]
        return "__".join(_SAFE.sub("_", p) for p in parts)

    @property
    def is_reference(self) -> bool:
        """Whether this cell is a reference (oracle state / random CNN) rather than a pretrained encoder."""
        return self.magnitude == REFERENCE_MAGNITUDE


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class CellStore:
    """Finished cells on disk, one JSON file each, written atomically (temporary file, then rename).

    Args:
        run_dir: the study's run directory; cells go to ``<run_dir>/cells``.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.root = Path(run_dir) / "cells"

    def path(self, cell: Cell) -> Path:
        """Where ``cell``'s result lives."""
        return self.root / f"{cell.cell_id}.json"

    def done(self, cell: Cell) -> bool:
        """Whether ``cell`` has a finished result."""
        return self.path(cell).is_file()

    def load(self, cell: Cell) -> dict:
        """The stored result of ``cell``.

        Raises:
            FileNotFoundError: the cell has not finished.
            ValueError: the file is not valid JSON (it was not written by :meth:`save`); delete it to rerun.
        """
        path = self.path(cell)
        if not path.is_file():
            raise FileNotFoundError(f"cell {cell.cell_id!r} has no result at {path}")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a valid cell result ({err}); delete the file to rerun the cell") from None

    def save(self, cell: Cell, record: Mapping[str, Any]) -> Path:
        """Write ``record`` (plus the cell's fields) as ``cell``'s result, atomically."""
        payload = {**asdict(cell), "cell_id": cell.cell_id, **dict(record)}
        path = self.path(cell)
        _atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True, default=float))
        return path

    def records(self) -> list[dict]:
        """All finished results, sorted by cell id."""
        if not self.root.is_dir():
            return []
        return [json.loads(p.read_text()) for p in sorted(self.root.glob("*.json"))]


def run_cells(
    cells: Sequence[Cell],
    fn: Callable[[Cell], Mapping[str, Any]],
    store: CellStore,
    *,
    desc: str = "cells",
    on_done: Callable[[Cell, dict], None] | None = None,
) -> tuple[list[dict], dict]:
    """Run ``fn`` on every cell that has no stored result; load the others. A progress bar counts cells.

    Each result is stored the moment its cell finishes, with its wall time (``wall_s``), so killing the
    sweep loses at most the cell in flight.

    Args:
        cells: the cells, in the order to run them.
        fn: ``cell -> record`` (a JSON-serialisable mapping).
        store: where results are read and written.

    Keyword Args:
        desc: the progress bar's label.
        on_done: called with ``(cell, record)`` after each cell, run or loaded.

    Returns:
        ``(records, {"run": n_run, "skipped": n_skipped})``, records in the order of ``cells``.
    """
    records, n_run, n_skipped = [], 0, 0
    bar = progress(total=len(cells), desc=desc)
    try:
        for cell in cells:
            if store.done(cell):
                record = store.load(cell)
                n_skipped += 1
            else:
                bar.set_postfix_str(cell.cell_id)
                t0 = time.perf_counter()
                record = dict(fn(cell))
                record["wall_s"] = time.perf_counter() - t0
                store.save(cell, record)
                record = store.load(cell)
                n_run += 1
            records.append(record)
            if on_done is not None:
                on_done(cell, record)
            bar.update(1)
    finally:
        bar.close()
    return records, {"run": n_run, "skipped": n_skipped}


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    """Mean and standard error (sample std with ddof = 1, over sqrt(n)); the SE of one value is 0.

    Examples:
        >>> [round(x, 2) for x in mean_se([0.2, 0.4])]
        [0.3, 0.1]
        >>> mean_se([1.0])
        (1.0, 0.0)
    """
    values = [float(v) for v in values]
    if not values:
        raise ValueError("mean_se needs at least one value, got none")
    n = len(values)
    mean = sum(values) / n
    if n == 1:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var) / math.sqrt(n)


def aggregate_results(records: Sequence[Mapping[str, Any]], *, demo_counts: Sequence[int] | None = None) -> list[dict]:
    """Pool cells over demo counts, as Figure 4 aggregates "across environments, number of demos, and seeds".

    Every kept seed's success (``record["kept_successes"]``) of every demo count is one sample; the row holds
    their mean ± SE. Rows are keyed by (magnitude, objective, mode).

    Args:
        records: cell results with ``magnitude``, ``objective``, ``mode``, ``num_demos``, ``kept_successes``.

    Keyword Args:
        demo_counts: only pool these demo counts (default: all).
    """
    groups: dict[tuple, list] = defaultdict(list)
    demos: dict[tuple, set] = defaultdict(set)
    for rec in records:
        if demo_counts is not None and int(rec["num_demos"]) not in demo_counts:
            continue
        key = (rec["magnitude"], rec["objective"], rec["mode"])
        groups[key].extend(float(s) for s in rec["kept_successes"])
        demos[key].add(int(rec["num_demos"]))
    rows = []
    for (mag, obj, mode), vals in groups.items():
        mean, se = mean_se(vals)
        rows.append({
            "magnitude": mag, "objective": obj, "mode": mode, "success_mean": mean, "success_se": se,
            "num_samples": len(vals), "demo_counts": "+".join(str(d) for d in sorted(demos[(mag, obj, mode)])),
        })
    return rows


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike, columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` as CSV, atomically. Columns default to the union of the rows' keys, in first-seen order.

    Lists are written as ``;``-joined strings.
    """
    path = Path(path)
    if columns is None:
        columns = []
        for row in rows:
            columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (";".join(str(x) for x in v) if isinstance(v, (list, tuple)) else v) for k, v in row.items()})
    _atomic_write_text(path, buf.getvalue())
    return path


_MODE_STYLE = {"frozen": ("tab:blue", "o"), "lpft": ("tab:orange", "s"), "finetune": ("tab:green", "^")}
_MODE_LABEL = {"frozen": "frozen", "lpft": "LP-FT", "finetune": "full finetune"}
_REF_STYLE = {"state": ("black", "--", "oracle state"), "random_cnn": ("gray", ":", "random CNN (scratch)")}


def plot_shift_results(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    magnitudes: Sequence[str],
    title: str = "",
    xlabel: str = "shift magnitude",
) -> Path:
    """A Figure-4-style plot: success vs shift magnitude, one line per adaptation mode, one panel per objective.

    References (oracle state, random CNN) are horizontal lines with a shaded ± SE band.

    Args:
        rows: the output of :func:`aggregate_results`.
        path: the PNG to write (atomically).

    Keyword Args:
        magnitudes: the x axis, in order.
        title: the figure title.
        xlabel: the x axis label.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objectives = sorted({r["objective"] for r in rows if r["magnitude"] != REFERENCE_MAGNITUDE})
    refs = {r["objective"]: r for r in rows if r["magnitude"] == REFERENCE_MAGNITUDE}
    n = max(len(objectives), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False, sharey=True)
    xs = list(range(len(magnitudes)))
    for ax, obj in zip(axes[0], objectives or [""]):
        for mode in ("frozen", "lpft", "finetune"):
            pts = {r["magnitude"]: r for r in rows if r["objective"] == obj and r["mode"] == mode}
            if not pts:
                continue
            px = [i for i, m in enumerate(magnitudes) if m in pts]
            py = [pts[magnitudes[i]]["success_mean"] for i in px]
            pe = [pts[magnitudes[i]]["success_se"] for i in px]
            color, marker = _MODE_STYLE[mode]
            ax.errorbar(px, py, yerr=pe, color=color, marker=marker, capsize=3, label=_MODE_LABEL[mode])
        for ref, (color, style, label) in _REF_STYLE.items():
            if ref in refs:
                m, s = refs[ref]["success_mean"], refs[ref]["success_se"]
                ax.axhline(m, color=color, linestyle=style, label=label)
                ax.axhspan(m - s, m + s, color=color, alpha=0.1)
        ax.set_xticks(xs)
        ax.set_xticklabels(magnitudes, rotation=20)
        ax.set_xlabel(xlabel)
        ax.set_title(obj)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    return path


# ================================================================================ training pieces
#: Pretraining objectives of the study (Paper B §3 and §5.1).
OBJECTIVES = ("vae", "fp", "fp_action", "tcn")
#: Reference policies (Paper B §4): BC on ground-truth state, BC through a randomly initialised CNN.
REFERENCES = ("state", "random_cnn")
#: Adaptation modes of pretrained encoders (Paper B §3, §5.2).
MODES = ("frozen", "lpft", "finetune")


def load_steps(dataset, entries: Sequence) -> TensorDictBase:
    """The steps of a demo dataset (or subset) as an in-memory TensorDict holding only ``entries``.

    Raises:
        KeyError: an entry the dataset does not store (the stored keys are listed).
    """
    td = dataset.td
    stored = set(td.keys(True, True))
    missing = [e for e in entries if e not in stored]
    if missing:
        raise KeyError(f"{dataset.root}: no entries {missing} in the dataset (stored: {sorted(map(str, stored))})")
    return td.select(*entries).to_tensordict()


@torch.no_grad()
def encode_frames(encoder: nn.Module, images: torch.Tensor, *, batch_size: int = 256) -> torch.Tensor:
    """The encoder's latents of ``images`` ``[N, C, H, W]`` (eval mode, in chunks), float32 ``[N, D]``."""
    modes = [(m, m.training) for m in encoder.modules()]
    encoder.eval()
    try:
        return torch.cat([encoder(images[i:i + batch_size]) for i in range(0, images.shape[0], batch_size)], 0)
    finally:
        for m, training in modes:  # restore each module's own mode (batch norms may be pinned to eval)
            m.training = training


def make_pretraining_loss(objective: str, encoder: nn.Module, *, image_size: int, widths: Sequence[int],
                          blocks_per_stage: int, latent_dim: int, action_dim: int, horizon: int = 5, beta: float = 1e-4):
    """The LossModule of a pretraining objective, with a fresh FitVid decoder where it needs one.

    Args:
        objective: one of :data:`OBJECTIVES`: ``"vae"`` (β-VAE reconstruction), ``"fp"`` (forward prediction of
            frame t + ``horizon``), ``"fp_action"`` (the same, action-conditioned), ``"tcn"`` (time-contrastive InfoNCE).
        encoder: a variational :class:`~torchrl_skills.modules.FitVidEncoder` (TCN uses its mean).

    Raises:
        ValueError: an unknown objective.
    """
    from torchrl_skills.modules import FitVidDecoder
    from torchrl_skills.objectives import BetaVAELoss, ForwardPredictionLoss, TCNLoss

    dec = dict(latent_dim=latent_dim, image_size=image_size, widths=tuple(widths), blocks_per_stage=blocks_per_stage)
    if objective == "vae":
        return BetaVAELoss(encoder, FitVidDecoder(**dec), beta=beta)
    if objective == "fp":
        return ForwardPredictionLoss(encoder, FitVidDecoder(**dec), horizon=horizon, beta=beta)
    if objective == "fp_action":
        return ForwardPredictionLoss(encoder, FitVidDecoder(**dec, cond_dim=horizon * action_dim), horizon=horizon,
                                     condition_on_actions=True, beta=beta)
    if objective == "tcn":
        return TCNLoss(encoder)
    raise ValueError(f"unknown pretraining objective {objective!r}; valid: {list(OBJECTIVES)}")


def _window_shape(objective: str, batch_frames: int, horizon: int, video_len: int) -> tuple[int, int]:
    """(windows per batch, window length) so that about ``batch_frames`` frames are encoded per step."""
    if objective == "vae":
        return batch_frames, 1
    if objective in ("fp", "fp_action"):
        return max(1, batch_frames // horizon), 2 * horizon
    return max(2, batch_frames // 4), max(3, video_len)  # tcn: 4 frames per video, whole videos


def pretrain_encoder(
    objective: str,
    dataset,
    ckpt_path: str | os.PathLike,
    *,
    image_size: int,
    widths: Sequence[int],
    blocks_per_stage: int,
    latent_dim: int,
    steps: int,
    batch_frames: int,
    lr: float = 1e-3,
    horizon: int = 5,
    beta: float = 1e-4,
    seed: int = 0,
    checkpoint_every: int | None = None,
    desc: str = "pretrain",
) -> tuple[nn.Module, dict]:
    """Pretrain a FitVid encoder on a video dataset with one objective; resumable, cached at ``ckpt_path``.

    A finished checkpoint (``done: True``) is loaded instead of training again; a partial one resumes at its step.
    The encoder used downstream is the last checkpoint (Paper B picks it with a frozen probe on one downstream task,
    A.2; the study does not).

    Args:
        objective: one of :data:`OBJECTIVES`.
        dataset: a :class:`~torchrl_skills.data.DemoDataset` of videos (actions are read by ``"fp_action"`` only).
        ckpt_path: the checkpoint file.

    Keyword Args:
        image_size, widths, blocks_per_stage, latent_dim: the FitVid encoder/decoder sizes.
        steps: gradient steps.
        batch_frames: frames encoded per step (Paper B: twice the episode length).
        lr: Adam learning rate (Paper B A.1: 1e-3).
        horizon: forward-prediction offset n (Paper B: 5).
        beta: β-VAE KL weight.
        seed: seeds the init and the sampler.
        checkpoint_every: steps between checkpoints (default: a quarter of ``steps``).
        desc: progress bar label.

    Returns:
        ``(encoder, info)``: the encoder in eval mode and ``{"final_loss", "steps", "wall_s", "loaded"}``.
    """
    from torchrl_skills import keys
    from torchrl_skills.modules import FitVidEncoder
    from torchrl_skills.utils.checkpoint import load_checkpoint, save_checkpoint
    from torchrl_skills.utils.run import seed_everything
    from torchrl_skills.utils.training import sum_losses

    if steps < 1:
        raise ValueError(f"pretraining steps must be >= 1, got {steps}")
    seed_everything(seed)
    encoder = FitVidEncoder(image_size=image_size, widths=tuple(widths), blocks_per_stage=blocks_per_stage,
                            latent_dim=latent_dim, variational=True)
    action_dim = int(dataset.td[keys.ACTION].shape[-1])
    loss = make_pretraining_loss(objective, encoder, image_size=image_size, widths=widths,
                                 blocks_per_stage=blocks_per_stage, latent_dim=latent_dim, action_dim=action_dim,
                                 horizon=horizon, beta=beta)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    ckpt_path = Path(ckpt_path)
    start, history = 0, []
    if ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, {"loss": loss}, {"optim": optim})
        start, history = int(state["step"]), list(state.get("history", []))
        if state.get("done"):
            encoder.eval()
            return encoder, {"final_loss": history[-1] if history else math.nan, "steps": start, "wall_s": 0.0, "loaded": True}
    video_len = int(max(dataset.episode_lengths))
    n_win, win_len = _window_shape(objective, batch_frames, horizon, video_len)
    pad = objective != "fp" and objective != "fp_action"
    buffer = dataset.window_buffer(batch_size=n_win, slice_len=min(win_len, video_len) if pad else win_len,
                                   pad=pad, seed=seed + start)
    every = checkpoint_every or max(1, steps // 4)
    t0 = time.perf_counter()
    loss.train()
    bar = progress(range(start, steps), total=steps - start, desc=desc)
    running = None
    for step in bar:
        batch = buffer.sample()
        out = loss(batch)
        total = sum_losses(out)
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        value = float(total.detach())
        running = value if running is None else 0.95 * running + 0.05 * value
        if step % 10 == 0:
            bar.set_postfix(loss=f"{running:.4f}")
            history.append(running)
        if (step + 1) % every == 0 or step + 1 == steps:
            save_checkpoint(ckpt_path, {"loss": loss}, {"optim": optim}, step=step + 1, history=history,
                            done=step + 1 == steps, objective=objective)
    encoder.eval()
    return encoder, {"final_loss": running, "steps": steps, "wall_s": time.perf_counter() - t0, "loaded": False}


def _policy_inputs(mode: str, latent_key, state_key, object_state_key) -> list:
    return [object_state_key, state_key] if mode == "state" else [latent_key, state_key]


def _val_mse(head: nn.Module, inputs: Sequence[torch.Tensor], action: torch.Tensor) -> float:
    """Mean squared error of the Gaussian mean against the expert actions (Paper B A.2's selection metric)."""
    was = head.training
    head.eval()
    with torch.no_grad():
        loc, _ = head(*inputs)
    head.train(was)
    return float((loc - action).pow(2).sum(-1).mean())


def _batchnorm_eval(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


class StandardizedHead(nn.Module):
    """A policy head whose concatenated inputs are standardised with fixed statistics of the training demos.

    ``forward(*inputs) = head((cat(inputs) - mean) / std)``; ``mean`` / ``std`` are buffers (saved, never trained).

    Examples:
        >>> from torchrl_skills.modules import GaussianMLP
        >>> head = StandardizedHead(GaussianMLP(3, 2, num_cells=(8,)), torch.zeros(3), torch.ones(3))
        >>> [t.shape for t in head(torch.randn(5, 1), torch.randn(5, 2))]
        [torch.Size([5, 2]), torch.Size([5, 2])]
    """

    def __init__(self, head: nn.Module, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.head = head
        self.register_buffer("mean", mean.detach().clone().float())
        self.register_buffer("std", std.detach().clone().float().clamp_min(1e-6))

    def forward(self, *inputs: torch.Tensor):
        x = torch.cat([i.to(self.mean.dtype) for i in inputs], -1) if len(inputs) > 1 else inputs[0]
        return self.head((x - self.mean) / self.std)


def train_bc_policy(
    mode: str,
    train: TensorDictBase,
    val: TensorDictBase,
    *,
    encoder: nn.Module | None,
    hidden: Sequence[int],
    steps: int,
    batch_size: int,
    finetune_steps: int,
    finetune_batch_size: int,
    lr_probe: float = 1e-3,
    lr_finetune: float = 1e-4,
    num_checkpoints: int = 4,
    standardize: bool = True,
    batchnorm_eval: bool = True,
    warmup_fraction: float = 0.25,
    seed: int = 0,
    image_key=None,
    state_key=None,
    object_state_key=None,
    action_key=None,
) -> dict:
    """Train one BC policy ``a = π([q(I), s])`` (Gaussian MLP head) in one adaptation mode; keep its best checkpoint.

    Schedules (see :mod:`torchrl_skills.adaptation.lpft`; "head phase" = ``steps`` steps of the head alone at
    ``lr_probe`` on latents computed once by the frozen encoder, batches of ``batch_size``; "finetune phase" =
    ``finetune_steps`` steps of head and encoder at ``lr_finetune``, images through the encoder, batches of
    ``finetune_batch_size``):

    * ``"frozen"``: head phase; ``"state"``: head phase on ``[object_state; state]`` (no encoder);
    * ``"lpft"``: head phase (the linear probe), then the finetune phase;
    * ``"finetune"``: the finetune phase alone;
    * ``"random"``: ``"lpft"``'s schedule from the randomly initialised ``encoder`` passed in (the random-CNN
      reference gets the same optimisation budget as the pretrained LP-FT cells, so only pretraining differs).

    Encoders are copied, never changed in place. The held-out action MSE on ``val`` is measured at
    ``num_checkpoints`` evenly spaced steps of the last phase (plus, for LP-FT and the random CNN, the end of the
    linear probe) and the checkpoint with the lowest one is kept (Paper B A.2's offline selection).

    Args:
        mode: one of ``"frozen"``, ``"lpft"``, ``"finetune"``, ``"state"``, ``"random"``.
        train: in-memory demo steps with image, state, object state and action entries.
        val: held-out validation steps, same entries.

    Keyword Args:
        encoder: the (pretrained or random) encoder; ``None`` for ``"state"``.
        hidden: the head's hidden sizes (Paper B: 4 × 2048).
        steps: head-phase steps.
        batch_size: head-phase batch (Paper B: 8 × the episode length).
        finetune_steps: finetune-phase steps.
        finetune_batch_size: finetune-phase batch.
        lr_probe, lr_finetune: Adam rates (Paper B: 1e-3 head-only / state, 1e-4 finetuning).
        num_checkpoints: checkpoints compared by held-out MSE.
        standardize: standardise the head's inputs with the training demos' mean / std (of the latents of the
            encoder as given, and of the states); without it the unscaled MetaWorld states train the oracle slowly.
        batchnorm_eval: keep the encoder's batch norms on their (pretraining) running statistics while it is
            finetuned. Switching them to batch statistics of small, correlated demo batches at the start of LP-FT's
            finetune phase shifted the latents so much that the held-out MSE rose tenfold (0.027 -> 0.23-0.30)
            and success fell from 1.0 to 0 in our cpu runs.
        warmup_fraction: the finetune phase's learning rates rise linearly over this share of its steps. Adam's
            first steps move every encoder weight by about the full rate, which wrecked the probe's solution.
        seed: seeds the init and the batches.
        image_key, state_key, object_state_key, action_key: entry names (defaults from :mod:`torchrl_skills.keys`).

    Returns:
        ``{"head", "encoder", "val_mse", "best_step", "train_loss", "mode", "seed", "in_keys"}``: the best
        checkpoint's head and encoder (copies; ``encoder`` is ``None`` for ``"state"``), its held-out MSE and the
        step it was taken at.
    """
    import copy

    from torchrl_skills import keys
    from torchrl_skills.adaptation.lpft import make_optimizer
    from torchrl_skills.modules import GaussianMLP, make_gaussian_policy
    from torchrl_skills.objectives import GaussianBCLoss
    from torchrl_skills.utils.run import seed_everything

    image_key = image_key or keys.IMAGE
    state_key = state_key or keys.STATE
    object_state_key = object_state_key or keys.OBJECT_STATE
    action_key = action_key or keys.ACTION
    latent_key = keys.LATENT
    if mode not in ("frozen", "lpft", "finetune", "state", "random"):
        raise ValueError(f"unknown BC mode {mode!r}; valid: frozen, lpft, finetune, state, random")
    if (mode == "state") != (encoder is None):
        raise ValueError(f"mode {mode!r}: pass encoder=None exactly for mode='state'")
    head_steps = 0 if mode == "finetune" else int(steps)
    ft_steps = int(finetune_steps) if mode in ("lpft", "finetune", "random") else 0
    if head_steps + ft_steps < 1 or steps < 0 or finetune_steps < 0:
        raise ValueError(f"mode {mode!r} needs steps >= 1 (head) / finetune_steps >= 1; got {steps}, {finetune_steps}")
    seed_everything(seed)
    gen = torch.Generator().manual_seed(seed)
    enc = copy.deepcopy(encoder) if encoder is not None else None
    in_keys = _policy_inputs(mode, latent_key, state_key, object_state_key)
    action_dim = int(train[action_key].shape[-1])
    if mode == "state":
        in_dim = int(train[object_state_key].shape[-1] + train[state_key].shape[-1])
    else:
        in_dim = int(enc.latent_dim + train[state_key].shape[-1])
    head = GaussianMLP(in_dim, action_dim, num_cells=tuple(hidden))
    if mode != "state" and head_steps:  # latents of the (still frozen) encoder, computed once
        train_lat = encode_frames(enc, train[image_key])
        val_lat = encode_frames(enc, val[image_key])
    if standardize:
        if mode == "state":
            x = torch.cat([train[object_state_key], train[state_key]], -1)
        else:
            lat = train_lat if head_steps else encode_frames(enc, train[image_key])
            x = torch.cat([lat, train[state_key].to(lat.dtype)], -1)
        head = StandardizedHead(head, x.mean(0), x.std(0))
    two_phase = mode in ("lpft", "random") and head_steps > 0 and ft_steps > 0
    if mode in ("lpft", "random"):
        sched_mode = "lpft" if two_phase else ("frozen" if ft_steps == 0 else "finetune")
    else:
        sched_mode = mode
    sched = make_optimizer(sched_mode, enc, head, lp_epochs=1 if sched_mode == "lpft" else None, lr_probe=lr_probe,
                           lr_finetune=lr_finetune)
    head_loss = GaussianBCLoss(make_gaussian_policy(head, obs_keys=in_keys))
    full_loss = GaussianBCLoss(make_gaussian_policy(head, encoder=enc, obs_keys=in_keys, image_key=image_key)) \
        if ft_steps else None
    n = train.batch_size[0]
    total = head_steps + ft_steps
    if ft_steps and not two_phase and batchnorm_eval:
        _batchnorm_eval(enc)

    def val_error(finetuning: bool) -> float:
        if mode == "state":
            inputs = [val[object_state_key], val[state_key]]
        elif finetuning:
            inputs = [encode_frames(enc, val[image_key]), val[state_key]]
        else:
            inputs = [val_lat, val[state_key]]
        return _val_mse(head, inputs, val[action_key])

    last_start = head_steps if ft_steps else 0
    span = total - last_start
    check_at = sorted({last_start + max(1, round(span * (i + 1) / num_checkpoints)) for i in range(num_checkpoints)})
    if two_phase:
        check_at = sorted(set(check_at) | {head_steps})  # the linear probe's end is a candidate checkpoint too
    warmup = max(1, round(warmup_fraction * ft_steps)) if ft_steps else 0
    base_lrs = None
    best = {"val_mse": math.inf, "best_step": None, "head": None, "encoder": None}
    losses = []
    head.train()
    for step in range(1, total + 1):
        finetuning = step > head_steps
        if finetuning and warmup:
            if base_lrs is None:
                base_lrs = [g["lr"] for g in sched.optimizer.param_groups]
            k = step - head_steps
            for g, lr in zip(sched.optimizer.param_groups, base_lrs):
                g["lr"] = lr * min(1.0, k / warmup)
        idx = torch.randint(n, (finetune_batch_size if finetuning else batch_size,), generator=gen)
        if mode == "state":
            out = head_loss(train[idx].select(object_state_key, state_key, action_key))
        elif finetuning:
            out = full_loss(train[idx].select(image_key, state_key, action_key))
        else:
            batch = train[idx].select(state_key, action_key)
            batch.set(latent_key, train_lat[idx])
            out = head_loss(batch)
        sched.optimizer.zero_grad(set_to_none=True)
        out["loss_bc"].backward()
        sched.optimizer.step()
        losses.append(float(out["loss_bc"].detach()))
        if two_phase and step == head_steps:
            sched.step_epoch()  # linear probe done: finetune everything
            if batchnorm_eval:
                _batchnorm_eval(enc)
        if step in check_at:
            err = val_error(finetuning)
            if err < best["val_mse"]:
                best = {"val_mse": err, "best_step": step, "head": copy.deepcopy(head.state_dict()),
                        "encoder": copy.deepcopy(enc.state_dict()) if enc is not None else None}
    head.load_state_dict(best["head"])
    if enc is not None:
        enc.load_state_dict(best["encoder"])
        enc.eval()
    head.eval()
    return {"head": head, "encoder": enc, "val_mse": best["val_mse"], "best_step": best["best_step"],
            "train_loss": sum(losses[-20:]) / len(losses[-20:]), "mode": mode, "seed": seed, "in_keys": in_keys}


class UnbatchedImages(nn.Module):
    """Lets an image encoder take one unbatched image ``[C, H, W]`` (what an unbatched env emits) too.

    Examples:
        >>> enc = UnbatchedImages(nn.Sequential(nn.Flatten(-3), nn.Linear(12, 2)))
        >>> enc(torch.zeros(3, 2, 2)).shape, enc(torch.zeros(5, 3, 2, 2)).shape
        (torch.Size([2]), torch.Size([5, 2]))
    """

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim == 3:
            return self.encoder(image.unsqueeze(0)).squeeze(0)
        return self.encoder(image)


def make_eval_policy(result: Mapping[str, Any]) -> nn.Module:
    """The deployable actor of a :func:`train_bc_policy` result: ``[encoder] -> head``, reading the env's entries."""
    from torchrl_skills.modules import make_gaussian_policy

    enc = result["encoder"]
    enc = UnbatchedImages(enc) if enc is not None else None
    return make_gaussian_policy(result["head"], encoder=enc, obs_keys=result["in_keys"]).eval()


def evaluate_policy(policy: nn.Module, env, *, episodes: int, max_steps: int, seed: int) -> dict:
    """Success rate of ``policy`` over ``episodes`` closed-loop episodes (deterministic actions: the Gaussian mean)."""
    from torchrl_skills.evaluation.rollout import rollout_episodes

    result = rollout_episodes(env, policy, episodes, max_steps=max_steps, seed=seed, deterministic=True)
    return {"success_rate": result.success_rate, "mean_length": result.mean_length,
            "successes": [bool(s) for s in result.success.tolist()]}


@dataclass
class BCSettings:
    """BC hyperparameters shared by every cell (see :func:`train_bc_policy`)."""

    hidden: tuple = (256, 256, 256, 256)
    steps: int = 1000
    batch_size: int = 128
    finetune_steps: int = 200
    finetune_batch_size: int = 32
    lr_probe: float = 1e-3
    lr_finetune: float = 1e-4
    num_checkpoints: int = 4


@dataclass
class StudyContext:
    """What every cell of one study needs: demos, validation steps, encoders, the target env and the settings.

    Attributes:
        demos: ``num_demos -> in-memory steps`` of the first ``num_demos`` downstream demos.
        val: held-out validation steps (the offline selection set).
        encoders: ``(magnitude, objective) -> pretrained encoder``.
        make_random_encoder: ``seed -> randomly initialised encoder`` (the random-CNN reference).
        eval_env: the target env (reused by every cell).
        bc: :class:`BCSettings`.
        num_seeds: BC seeds per cell (Paper B: 5).
        keep_seeds: seeds kept by held-out MSE (Paper B: 3).
        eval_episodes: rollouts per kept seed (Paper B: 50).
        max_steps: rollout step limit.
        seed: base seed (BC seed ``s`` of a cell is ``1000 * seed + s``; rollouts are seeded with ``eval_seed``).
        eval_seed: the rollouts' env seed (every policy sees the same episodes).
    """

    demos: Callable[[int], TensorDictBase]
    val: TensorDictBase
    encoders: Mapping[tuple, nn.Module]
    make_random_encoder: Callable[[int], nn.Module]
    eval_env: Any
    bc: BCSettings
    num_seeds: int = 5
    keep_seeds: int = 3
    eval_episodes: int = 50
    max_steps: int = 100
    seed: int = 0
    eval_seed: int = 12345


def run_study_cell(cell: Cell, ctx: StudyContext) -> dict:
    """Train ``ctx.num_seeds`` BC policies for ``cell``, keep the ``ctx.keep_seeds`` lowest held-out MSEs, evaluate them.

    Returns:
        the cell's record: per-seed held-out MSE, the kept seeds and their success rates, ``success_mean`` ±
        ``success_se`` (standard error over kept seeds, ddof = 1; 0 with one seed) and the train / eval times.
    """
    from torchrl_skills.evaluation.selection import mean_stderr

    if cell.objective == "state":
        mode = "state"
    elif cell.objective == "random_cnn":
        mode = "random"
    else:
        mode = cell.mode
        if (cell.magnitude, cell.objective) not in ctx.encoders:
            raise KeyError(f"cell {cell.cell_id}: no pretrained encoder for {(cell.magnitude, cell.objective)}; "
                           f"have {sorted(ctx.encoders)}")
    train = ctx.demos(cell.num_demos)
    t0 = time.perf_counter()
    results = []
    for s in range(ctx.num_seeds):
        seed = 1000 * ctx.seed + s
        if mode == "state":
            encoder = None
        elif mode == "random":
            encoder = ctx.make_random_encoder(seed)
        else:
            encoder = ctx.encoders[(cell.magnitude, cell.objective)]
        results.append(train_bc_policy(mode, train, ctx.val, encoder=encoder, seed=seed, **asdict(ctx.bc)))
    train_s = time.perf_counter() - t0
    mse = [r["val_mse"] for r in results]
    kept = sorted(range(len(results)), key=lambda i: mse[i])[: ctx.keep_seeds]
    t1 = time.perf_counter()
    evals = [evaluate_policy(make_eval_policy(results[i]), ctx.eval_env, episodes=ctx.eval_episodes,
                             max_steps=ctx.max_steps, seed=ctx.eval_seed) for i in kept]
    eval_s = time.perf_counter() - t1
    successes = [e["success_rate"] for e in evals]
    mean, se = mean_stderr(successes)
    episodes = [s for e in evals for s in e["successes"]]
    p = sum(episodes) / len(episodes)
    return {
        "policy_mode": mode,
        "val_mse": mse,
        "best_steps": [r["best_step"] for r in results],
        "train_loss": [r["train_loss"] for r in results],
        "kept_seeds": [results[i]["seed"] for i in kept],
        "kept_val_mse": [mse[i] for i in kept],
        "kept_successes": successes,
        "kept_mean_length": [e["mean_length"] for e in evals],
        "success_mean": mean,
        "success_se": 0.0 if math.isnan(se) else se,
        "episode_se": math.sqrt(p * (1 - p) / len(episodes)),
        "num_episodes": len(episodes),
        "num_train_steps": int(train.batch_size[0]),
        "train_s": train_s,
        "eval_s": eval_s,
    }
