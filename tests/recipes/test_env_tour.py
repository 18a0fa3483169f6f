"""env-tour: the smoke preset runs in-process, writes a real frame strip, and reports step rates."""
from __future__ import annotations

import imageio.v2 as imageio
import pytest

from torchrl_skills.recipes import env_tour


def test_smoke_preset(tmp_path):
    cfg = env_tour.smoke()
    cfg.log.run_dir = str(tmp_path)
    out = env_tour.main(cfg)
    res = out["robosuite/Lift"]
    assert res["steps"] == cfg.steps and res["steps_per_s"] > 0
    assert res["language_instruction"] == "lift the red cube"
    assert res["policy"] in ("expert", "random")
    strip = imageio.imread(res["strip"])
    assert strip.shape == (32, 32 * cfg.frames, 3)
    assert strip.std() > 5  # a rendered scene, not a blank frame
    assert (tmp_path / "config.json").exists()


def test_config_validation():
    with pytest.raises(ValueError, match="frames"):
        env_tour.EnvTourConfig(steps=3, frames=5)
    with pytest.raises(ValueError, match="policy"):
        env_tour.EnvTourConfig(policy="human")
    with pytest.raises(ValueError, match="log.backend"):
        env_tour.TourLogConfig(backend="tensorboard")
