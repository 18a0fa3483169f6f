"""make_transforms / RandomShift: shapes, dtypes, the shift itself, and check_env_specs on a real env."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_skills import keys
from torchrl_skills.envs.robosuite import RobosuiteEnv
from torchrl_skills.envs.transforms import RandomShift, make_transforms


def _batch(h=40, w=40, n=2):
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.IMAGE: torch.randint(0, 256, (n, 3, h, w), dtype=torch.uint8, generator=g),
            keys.STATE: torch.randn(n, 9, generator=g),
            keys.OBJECT_STATE: torch.randn(n, 10, generator=g),
        },
        [n],
    )


def test_compose_shapes_dtypes_and_cat():
    td = _batch()
    image = td[keys.IMAGE].clone()
    t = make_transforms(image_keys=[keys.IMAGE], image_size=None, state_keys=[keys.STATE, keys.OBJECT_STATE],
                        out_key=("observation", "proprio"))
    out = t(td.clone())
    assert out[keys.IMAGE].dtype == torch.float32
    torch.testing.assert_close(out[keys.IMAGE], image.float() / 255)  # CHW kept, scaled to [0, 1]
    torch.testing.assert_close(out["observation", "proprio"], torch.cat([td[keys.STATE], td[keys.OBJECT_STATE]], -1))
    assert keys.STATE in out.keys(True)  # inputs kept


def test_non_square_resize_is_height_by_width():
    out = make_transforms(image_keys=[keys.IMAGE], image_size=(24, 32), state_keys=())(_batch())
    assert out[keys.IMAGE].shape == (2, 3, 24, 32)


def test_random_shift_is_an_integer_translation():
    x = torch.rand(4, 3, 16, 16)
    t = RandomShift(2, in_keys=[keys.IMAGE], seed=0)
    y = t(TensorDict({keys.IMAGE: x.clone()}, [4]))[keys.IMAGE]
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    shifts = []
    for i in range(4):
        found = [(r, c) for r in range(5) for c in range(5) if torch.equal(padded[i, :, r:r + 16, c:c + 16], y[i])]
        assert found, f"image {i} is not a shifted crop of the padded input"
        shifts.append(found[0])
    assert len(set(shifts)) > 1  # each image gets its own offset
    t.eval()
    assert torch.equal(t(TensorDict({keys.IMAGE: x.clone()}, [4]))[keys.IMAGE], x)
    with pytest.raises(TypeError, match="float"):
        RandomShift(2, in_keys=[keys.IMAGE])(TensorDict({keys.IMAGE: torch.zeros(1, 3, 8, 8, dtype=torch.uint8)}, [1]))
    with pytest.raises(ValueError, match=">= 0"):
        make_transforms(random_shift=-1)


def test_check_env_specs_with_transforms():
    env = RobosuiteEnv("Lift", cameras=("agentview", "robot0_eye_in_hand"), image_size=24, seed=0)
    tenv = TransformedEnv(env, make_transforms(image_size=16, random_shift=2, state_keys=[keys.STATE, keys.OBJECT_STATE],
                                               out_key=("observation", "proprio")))
    try:
        check_env_specs(tenv)
        td = tenv.rollout(2)
        assert td[keys.IMAGE].shape == (2, 3, 16, 16) and td[keys.IMAGE].dtype == torch.float32
        assert td[keys.WRIST_IMAGE].shape == (2, 3, 16, 16)
        assert td["observation", "proprio"].shape == (2, 9 + 23)  # proprio + the 23-d slot object state
        assert 0.0 <= td[keys.IMAGE].min() and td[keys.IMAGE].max() <= 1.0
    finally:
        tenv.close()
