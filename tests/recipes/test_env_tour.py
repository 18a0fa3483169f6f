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
    assert strip.shape == (env_tour.LABEL_HEIGHT + 32, 32 * cfg.frames, 3)  # label band + one camera row
    assert strip.std() > 5  # a rendered scene, not a blank frame
    assert (tmp_path / "config.json").exists()


def test_config_validation():
    with pytest.raises(ValueError, match="frames"):
        env_tour.EnvTourConfig(steps=3, frames=5)
    with pytest.raises(ValueError, match="policy"):
        env_tour.EnvTourConfig(policy="human")
    with pytest.raises(ValueError, match="log.backend"):
        env_tour.TourLogConfig(backend="tensorboard")


def test_metaworld_camera_yaw_is_applied_and_shifted_strips_keep_the_plain_ones(tmp_path):
    """camera_yaw orbits MetaWorld's corner camera too (it was ignored), and a shifted tour writes its own file."""
    import imageio.v2 as imageio

    from torchrl_skills.recipes import env_tour

    base = dict(tasks=["metaworld/pick-place-v3"], steps=4, frames=2, image_size=32,
                log=env_tour.TourLogConfig(run_dir=str(tmp_path), backend="none"))
    plain = env_tour.main(env_tour.EnvTourConfig(**base))["metaworld/pick-place-v3"]["strip"]
    shifted = env_tour.main(env_tour.EnvTourConfig(camera_yaw=30.0, **base))["metaworld/pick-place-v3"]["strip"]
    assert plain.endswith("metaworld_pick-place-v3.png") and shifted.endswith("metaworld_pick-place-v3_yaw30.png")
    a, b = imageio.imread(plain), imageio.imread(shifted)
    h = env_tour.LABEL_HEIGHT
    assert a.shape == b.shape == (h + 32, 64, 3)
    assert (a[:h] < 128).any()  # the label band carries text
    assert abs(a[h:].astype(int) - b[h:].astype(int)).mean() > 5  # another viewpoint
