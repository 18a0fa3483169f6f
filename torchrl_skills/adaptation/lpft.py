"""Adaptation modes for a pretrained encoder + policy head, and the LP-FT schedule.

Paper B adapts a pretrained representation to a downstream BC task in one of three ways (§3, §5.2)
and compares to two references (§4):

=============  ===========================================  ==========================  =========
mode           what trains                                  encoder                     Adam lr
=============  ===========================================  ==========================  =========
``frozen``     head only                                    pretrained, frozen          1e-3
``finetune``   head + encoder                               pretrained, trained         1e-4
``lpft``       head only for ``lp_epochs``, then everything pretrained, frozen -> train 1e-3 -> 1e-4
``state``      head only (inputs: ground-truth state)       none                        1e-3
``random``     head + encoder                               randomly initialised        1e-4
=============  ===========================================  ==========================  =========

The learning rates are Paper B's (A.1): 1e-3 "when learning directly from the ground-truth
environment state or when using frozen representations", 1e-4 "when finetuning both the encoder
and the policy". LP-FT (Kumar et al. 2022) first trains the head on the frozen encoder ("linear
probe"; here the probe is the policy MLP, as in Paper B) and then finetunes everything; the LP
phase uses the frozen rate and the FT phase the finetuning rate for all parameters.

Freezing (:func:`~torchrl_skills.adaptation.freeze.freeze`) also pins the encoder's batch-norm
layers in eval mode, so their running statistics stay those of pretraining. ``random`` is the
same optimisation as ``finetune``; what makes it the reference is that the caller passes a freshly
initialised encoder instead of loading pretrained weights.

One optimizer serves the whole run: param group 0 is the head, group 1 (if any) the encoder. In
the LP phase the encoder group has ``lr = 0`` and its parameters have ``requires_grad=False`` (no
``.grad``, so Adam skips them); :meth:`AdaptationSchedule.step_epoch` switches to FT at the end of
epoch ``lp_epochs`` by unfreezing the encoder and setting both groups to ``lr_finetune`` (Adam
moments of the head are kept).

Reference:
    Paper B, §3, §5.2 and Appendix A.1; Kumar et al., "Fine-Tuning can Distort Pretrained Features
    and Underperform Out-of-Distribution", ICLR 2022.
"""
from __future__ import annotations

import logging
from typing import Any

import torch
from torch import nn

from torchrl_skills.adaptation.freeze import freeze, is_frozen, unfreeze

__all__ = ["ADAPTATION_MODES", "AdaptationSchedule", "make_optimizer"]

logger = logging.getLogger(__name__)

#: The adaptation modes and references, see the module docstring.
ADAPTATION_MODES = ("frozen", "finetune", "lpft", "state", "random")


class AdaptationSchedule:
    """An optimizer over ``head`` (+ ``encoder``) that implements one adaptation mode.

    Args:
        mode (str): one of :data:`ADAPTATION_MODES`.
        encoder (nn.Module or None): the image encoder (``None`` only for ``"state"``).
        head (nn.Module): the policy network (must not share parameters with ``encoder``).

    Keyword Args:
        lp_epochs (int): ``lpft`` only: epochs of linear probing before finetuning (>= 1). Paper B
            gives no value; required for ``lpft``.
        lr_probe (float): rate when only the head trains (frozen, state, LP phase). Defaults to 1e-3.
        lr_finetune (float): rate when the encoder trains too (finetune, random, FT phase).
            Defaults to 1e-4.
        optimizer_class (type): defaults to ``torch.optim.Adam`` (Paper B A.1).
        **optimizer_kwargs: passed to the optimizer (e.g. ``weight_decay``).

    Attributes:
        optimizer (torch.optim.Optimizer): the one optimizer of the run.
        epoch (int): epochs completed (incremented by :meth:`step_epoch`).
        phase (str): ``"head"`` (only the head trains) or ``"all"``.

    Examples:
        >>> enc, head = nn.Linear(4, 3), nn.Linear(3, 2)
        >>> sched = make_optimizer("lpft", enc, head, lp_epochs=1)
        >>> sched.phase, [g["lr"] for g in sched.optimizer.param_groups], enc.weight.requires_grad
        ('head', [0.001, 0.0], False)
        >>> sched.step_epoch()
        True
        >>> sched.phase, [g["lr"] for g in sched.optimizer.param_groups], enc.weight.requires_grad
        ('all', [0.0001, 0.0001], True)
    """

    def __init__(
        self,
        mode: str,
        encoder: nn.Module | None,
        head: nn.Module,
        *,
        lp_epochs: int | None = None,
        lr_probe: float = 1e-3,
        lr_finetune: float = 1e-4,
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        **optimizer_kwargs: Any,
    ) -> None:
        if mode not in ADAPTATION_MODES:
            raise ValueError(f"mode={mode!r}; expected one of {ADAPTATION_MODES}")
        if mode == "state":
            if encoder is not None:
                raise ValueError("mode='state' trains a policy on ground-truth state: pass encoder=None")
        elif encoder is None:
            raise ValueError(f"mode={mode!r} needs an encoder (encoder=None is only for mode='state')")
        if not isinstance(head, nn.Module):
            raise TypeError(f"head must be an nn.Module, got {type(head).__name__}")
        if mode == "lpft":
            if lp_epochs is None or int(lp_epochs) < 1:
                raise ValueError(f"mode='lpft' needs lp_epochs >= 1 (epochs of linear probing), got {lp_epochs!r}")
        elif lp_epochs is not None:
            raise ValueError(f"lp_epochs is only used by mode='lpft' (got mode={mode!r}, lp_epochs={lp_epochs})")
        if lr_probe <= 0 or lr_finetune <= 0:
            raise ValueError(f"learning rates must be > 0, got lr_probe={lr_probe}, lr_finetune={lr_finetune}")
        head_params = list(head.parameters())
        enc_params = list(encoder.parameters()) if encoder is not None else []
        shared = {id(p) for p in head_params} & {id(p) for p in enc_params}
        if shared:
            raise ValueError(
                f"head and encoder share {len(shared)} parameter tensors; pass the policy MLP as head "
                "and the image encoder as encoder (not the whole actor as head)"
            )
        if not head_params:
            raise ValueError("head has no parameters")
        self.mode = mode
        self.encoder = encoder
        self.head = head
        self.lp_epochs = None if lp_epochs is None else int(lp_epochs)
        self.lr_probe = float(lr_probe)
        self.lr_finetune = float(lr_finetune)
        self.epoch = 0

        groups = []
        if mode in ("frozen", "state"):
            groups.append({"params": head_params, "lr": self.lr_probe, "name": "head"})
            self.phase = "head"
        elif mode in ("finetune", "random"):
            groups.append({"params": head_params, "lr": self.lr_finetune, "name": "head"})
            groups.append({"params": enc_params, "lr": self.lr_finetune, "name": "encoder"})
            self.phase = "all"
        else:  # lpft
            groups.append({"params": head_params, "lr": self.lr_probe, "name": "head"})
            groups.append({"params": enc_params, "lr": 0.0, "name": "encoder"})
            self.phase = "head"
        self._apply_phase()
        self.optimizer = optimizer_class(groups, **optimizer_kwargs)

    # ------------------------------------------------------------------ state
    @property
    def encoder_trainable(self) -> bool:
        """Whether the encoder currently receives gradient updates."""
        return self.encoder is not None and self.phase == "all"

    def _apply_phase(self) -> None:
        if self.encoder is None:
            return
        if self.phase == "head":
            if not is_frozen(self.encoder):
                freeze(self.encoder)
        elif is_frozen(self.encoder):
            unfreeze(self.encoder, train=self.head.training)
        else:
            for p in self.encoder.parameters():
                p.requires_grad_(True)

    def _set_lrs(self) -> None:
        for g in self.optimizer.param_groups:
            if self.mode == "lpft":
                if self.phase == "all":
                    g["lr"] = self.lr_finetune
                else:
                    g["lr"] = self.lr_probe if g.get("name") == "head" else 0.0

    def step_epoch(self) -> bool:
        """Marks one epoch done; returns True if this call switched LP -> FT."""
        self.epoch += 1
        if self.mode == "lpft" and self.phase == "head" and self.epoch >= self.lp_epochs:
            self.phase = "all"
            self._apply_phase()
            self._set_lrs()
            logger.info("LP-FT: linear probing done after %d epochs; finetuning everything at lr %g",
                        self.epoch, self.lr_finetune)
            return True
        return False

    def state_dict(self) -> dict:
        """Epoch, phase and optimizer state (for ``save_checkpoint``)."""
        return {"mode": self.mode, "epoch": self.epoch, "phase": self.phase, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict` output and re-applies the freezing of that phase."""
        if state.get("mode") != self.mode:
            raise ValueError(f"checkpoint was saved with mode={state.get('mode')!r}, this schedule is mode={self.mode!r}")
        self.epoch = int(state["epoch"])
        self.phase = state["phase"]
        self._apply_phase()
        self.optimizer.load_state_dict(state["optimizer"])

    def __repr__(self) -> str:
        lrs = [g["lr"] for g in self.optimizer.param_groups]
        return f"{type(self).__name__}(mode={self.mode!r}, epoch={self.epoch}, phase={self.phase!r}, lrs={lrs})"


def make_optimizer(mode: str, encoder: nn.Module | None, head: nn.Module, **kwargs: Any) -> AdaptationSchedule:
    """Builds the :class:`AdaptationSchedule` of ``mode`` (same arguments).

    Examples:
        >>> enc, head = nn.Linear(4, 3), nn.Linear(3, 2)
        >>> make_optimizer("frozen", enc, head)
        AdaptationSchedule(mode='frozen', epoch=0, phase='head', lrs=[0.001])
        >>> make_optimizer("state", None, head)
        AdaptationSchedule(mode='state', epoch=0, phase='head', lrs=[0.001])
        >>> make_optimizer("finetune", enc, head)
        AdaptationSchedule(mode='finetune', epoch=0, phase='all', lrs=[0.0001, 0.0001])
    """
    return AdaptationSchedule(mode, encoder, head, **kwargs)
