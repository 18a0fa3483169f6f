"""The training jobs' own evaluation (utils.training.evaluation_hook / make_eval_env) on a LIBERO task, in the LIBERO
profile: LiberoEnv with the settle steps and the step limit, and eval.seeding=offset starting rollout i from init
state i mod 50. Skipped where LIBERO is not importable."""
import pytest
import torch

from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT, libero_available

if not libero_available():
    pytest.skip("LIBERO is not importable: install the LIBERO profile (scripts/install_libero.sh) and run "
                "`scripts/with_libero.sh .venv/bin/python -m pytest tests/libero`", allow_module_level=True)

from torchrl_skills import keys  # noqa: E402
from torchrl_skills.utils.training import EvalConfig, evaluation_hook, make_eval_env  # noqa: E402


class Still(torch.nn.Module):
    def forward(self, td):
        td[keys.ACTION] = torch.zeros(7)
        return td


def test_in_job_evaluation_runs_the_libero_protocol():
    task = f"libero/libero_90/{PAPER_A_LIBERO_HELDOUT[0]}"
    cfg = EvalConfig(task=task, num_rollouts=2, max_steps=3, every=1, cameras=["agentview", "robot0_eye_in_hand"],
                     image_size=128, object_state_dim=0, seed=49, seeding="offset")
    hook, close = evaluation_hook(cfg, Still, epochs=1, task_id=None)
    try:
        out = hook(1, {})
    finally:
        close()
    assert out["num_rollouts"] == 2 and out["mean_length"] == 3.0 and out["success_rate"] == 0.0
    with pytest.raises(ValueError, match="LIBERO envs have no object_state"):
        make_eval_env(EvalConfig(task=task, object_state_dim=23), Still())
