"""Rollouts with any TorchRL env and policy, success tables, T-CV / S-CV, figures, checkpoint selection."""
__all__ = []
# --- rollouts and paper A metrics ---
from torchrl_skills.evaluation.metrics import (  # noqa: E402
    ResultsTable, SuccessRecord, coefficient_of_variation, mean_success, s_cv, segment_statistics, skill_segments, t_cv,
)
from torchrl_skills.evaluation.plots import plot_skill_segmentation, plot_success_curve  # noqa: E402
from torchrl_skills.evaluation.rollout import (  # noqa: E402
    RolloutResult, frames_to_uint8_hwc, rollout_episodes, write_gif, write_png_strip,
)

__all__ += [
    "ResultsTable", "SuccessRecord", "coefficient_of_variation", "mean_success", "s_cv", "t_cv",
    "segment_statistics", "skill_segments", "plot_skill_segmentation", "plot_success_curve",
    "RolloutResult", "frames_to_uint8_hwc", "rollout_episodes", "write_gif", "write_png_strip",
]
# --- paper B selection ---
from torchrl_skills.evaluation.selection import SeedSelection, mean_stderr, select_checkpoint, select_seeds  # noqa: E402

__all__ += ["SeedSelection", "mean_stderr", "select_checkpoint", "select_seeds"]
# --- paper A: skill mechanism, segmentation against expert phases, Table-1 statistics ---
from torchrl_skills.evaluation.mechanism import skill_mechanism  # noqa: E402
from torchrl_skills.evaluation.segmentation import (  # noqa: E402
    boundaries, boundary_f1, normalized_mutual_information, random_baseline, random_segmentation, score_segmentation,
)
from torchrl_skills.evaluation.stats import bootstrap_ci, paired_test, table1_bootstrap, wilson_interval  # noqa: E402

__all__ += [
    "skill_mechanism", "boundaries", "boundary_f1", "normalized_mutual_information", "random_baseline",
    "random_segmentation", "score_segmentation", "bootstrap_ci", "paired_test", "table1_bootstrap", "wilson_interval",
]
# --- paper A, Appendix A: task prediction from a single observation ---
from torchrl_skills.evaluation.task_prediction import (  # noqa: E402
    TaskClassifier, episode_folds, plot_confusion, split_episodes, step_features, task_prediction_metrics,
)

__all__ += ["TaskClassifier", "episode_folds", "plot_confusion", "split_episodes", "step_features",
            "task_prediction_metrics"]
