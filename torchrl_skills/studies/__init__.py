"""Paper B's distribution-shift study: sweep cells, encoder pretraining, downstream BC, one cell's protocol.

=====================  ==============================================================================
module                 what it holds
=====================  ==============================================================================
``studies.cells``      :class:`Cell`, :class:`CellStore`, :func:`run_cells`, tables and the Figure-4 plot
``studies.pretraining`` :func:`pretrain_encoder` and the pretraining losses
``studies.bc``         :func:`train_bc_policy` (frozen / LP-FT / finetune / references) and evaluation
``studies.shift``      :class:`StudyContext` and :func:`run_study_cell`
``studies.verdicts``   Takeaways 1-3 as contrasts over encoders: cluster bootstrap, Holm, verdicts
=====================  ==============================================================================

The recipe that drives them is ``recipes/study_shift.py`` (``torchrl-skills study-shift``); the shift
definitions and their datasets live in ``envs/shifts.py`` and ``envs/shift_datasets.py``.
"""
from torchrl_skills.studies.bc import StandardizedHead, UnbatchedImages, evaluate_policy, make_eval_policy, train_bc_policy
from torchrl_skills.studies.cells import (
    REFERENCE_MAGNITUDE, Cell, CellStore, aggregate_by_encoder, aggregate_results, mean_se, plot_shift_results, run_cells,
    write_csv,
)
from torchrl_skills.studies.pretraining import (
    MODES, OBJECTIVES, REFERENCES, encode_frames, encoder_information, load_steps, make_pretraining_loss,
    plot_pretraining_curve, pretrain_encoder, probe_mse, select_encoder_by_probe,
)
from torchrl_skills.studies.shift import BCSettings, StudyContext, run_study_cell

__all__ = [
    "Cell", "CellStore", "run_cells", "mean_se", "aggregate_results", "aggregate_by_encoder", "write_csv",
    "plot_shift_results", "encoder_information",
    "REFERENCE_MAGNITUDE", "OBJECTIVES", "REFERENCES", "MODES", "load_steps", "encode_frames",
    "make_pretraining_loss", "pretrain_encoder", "plot_pretraining_curve", "select_encoder_by_probe", "probe_mse",
    "train_bc_policy", "StandardizedHead", "UnbatchedImages",
    "make_eval_policy", "evaluate_policy", "BCSettings", "StudyContext", "run_study_cell",
]
