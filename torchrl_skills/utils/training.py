"""Deprecated: the training plumbing moved to :mod:`torchrl_skills.training` (its own layer, above ``data``, ``envs``
and ``evaluation``); ``PadObservation`` moved to :mod:`torchrl_skills.envs.transforms` and ``format_acting`` to
:mod:`torchrl_skills.evaluation.report`.

Every name stays importable from here for one release, with a :class:`DeprecationWarning`; import it from its new
home instead. This shim is the one module of ``utils`` that imports upwards, and no module of the package imports it
(``tests/test_architecture.py``).
"""
from __future__ import annotations

import warnings

warnings.warn("torchrl_skills.utils.training is deprecated: import from torchrl_skills.training (PadObservation: "
              "torchrl_skills.envs.transforms; format_acting: torchrl_skills.evaluation.report)",
              DeprecationWarning, stacklevel=2)

from torchrl_skills.envs.transforms import PadObservation  # noqa: E402
from torchrl_skills.evaluation.report import format_acting  # noqa: E402
from torchrl_skills.training import *  # noqa: E402,F401,F403
from torchrl_skills.training import __all__ as _moved  # noqa: E402
from torchrl_skills.training.loop import _add_metrics  # noqa: E402,F401
from torchrl_skills.training.run_dir import _flatten  # noqa: E402,F401
from torchrl_skills.utils.checkpoint import set_rng_state  # noqa: E402,F401

__all__ = list(_moved) + ["PadObservation", "format_acting"]
__deprecated_shim__ = True
