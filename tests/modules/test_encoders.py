import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.encoders import (
    MLPEncoder,
    ObservationEncoder,
    ResNet18SpatialSoftmax,
    SmallConvEncoder,
    SpatialSoftmax,
    make_camera_encoder,
)


def test_spatial_softmax_finds_the_peak():
    x = torch.full((1, 1, 5, 5), -1e4)
    x[0, 0, 4, 0] = 0.0  # bottom-left
    ss = SpatialSoftmax(1, num_kp=1)
    with torch.no_grad():
        ss.conv.weight.fill_(1.0)
        ss.conv.bias.zero_()
    out = ss(x)
    assert torch.allclose(out, torch.tensor([[-1.0, 1.0]]), atol=1e-4)


@pytest.mark.parametrize("norm", ["batch", "group"])
def test_resnet18_trunk_shapes_and_norm(norm):
    torch.manual_seed(0)
    enc = ResNet18SpatialSoftmax(out_dim=64, norm=norm)
    out = enc(torch.rand(2, 3, 64, 64))
    assert out.shape == (2, 64)
    has_bn = any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    has_gn = any(isinstance(m, nn.GroupNorm) for m in enc.modules())
    assert has_bn == (norm == "batch") and has_gn == (norm == "group")
    # stem + layer1 + layer2 only: no layer3/layer4
    assert not hasattr(enc, "layer3")


def test_film_conditions_the_features():
    torch.manual_seed(0)
    enc = SmallConvEncoder(out_dim=8, channels=(4, 4), film_dim=3)
    with torch.no_grad():
        enc.film.lin.weight.normal_()
    img = torch.rand(2, 3, 16, 16)
    a, b = enc(img, torch.zeros(2, 3)), enc(img, torch.ones(2, 3))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="no condition"):
        enc(img)


def test_make_camera_encoder_errors():
    with pytest.raises(ValueError, match="kind must be"):
        make_camera_encoder("vit")
    with pytest.raises(ValueError, match="norm must be"):
        ResNet18SpatialSoftmax(norm="layer")


def _encoder(**kw):
    torch.manual_seed(0)
    return ObservationEncoder(
        [SmallConvEncoder(out_dim=8, channels=(4, 4)), SmallConvEncoder(out_dim=8, channels=(4, 4))],
        image_keys=[keys.IMAGE, keys.WRIST_IMAGE], state_dim=9, object_state_dim=3, num_tasks=3, task_embed_dim=4, **kw,
    )


def _batch(shape=(2, 5)):
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            keys.IMAGE: torch.randint(0, 256, (*shape, 3, 16, 16), generator=g, dtype=torch.uint8),
            keys.WRIST_IMAGE: torch.randint(0, 256, (*shape, 3, 16, 16), generator=g, dtype=torch.uint8),
            keys.STATE: torch.randn(*shape, 9, generator=g),
            keys.OBJECT_STATE: torch.randn(*shape, 3, generator=g),
            keys.TASK_ID: torch.randint(0, 3, (*shape, 1), generator=g),
        },
        batch_size=shape,
    )


def test_observation_encoder_layout_and_time_flattening():
    enc = _encoder()
    td = enc(_batch())
    feat = td[keys.FEATURE]
    assert feat.shape == (2, 5, 8 + 8 + 9 + 3 + 4) and enc.feature_dim == feat.shape[-1]
    # proprio and object state are copied verbatim after the camera features
    assert torch.equal(feat[..., 16:25], td[keys.STATE])
    assert torch.equal(feat[..., 25:28], td[keys.OBJECT_STATE])
    # [B, T] gives the same as the per-step [B] pass (time is only flattened)
    step = enc(_batch()[:, 2])
    assert torch.allclose(step[keys.FEATURE], feat[:, 2], atol=1e-6)
    # uint8 is scaled to [0, 1]: feeding floats /255 gives the same features
    f = _batch()
    f[keys.IMAGE] = f[keys.IMAGE].float() / 255
    f[keys.WRIST_IMAGE] = f[keys.WRIST_IMAGE].float() / 255
    assert torch.allclose(enc(f)[keys.FEATURE], feat, atol=1e-6)


def test_observation_encoder_given_task_embedding():
    enc = ObservationEncoder(state_dim=9, task_embedding_dim=5)
    td = TensorDict({keys.STATE: torch.zeros(2, 3, 9), keys.TASK_EMBEDDING: torch.ones(2, 3, 5)}, [2, 3])
    assert torch.equal(enc(td)[keys.FEATURE][..., 9:], torch.ones(2, 3, 5))
    assert enc.in_keys == [keys.STATE, keys.TASK_EMBEDDING]


def test_observation_encoder_set_keys_nested():
    enc = _encoder().set_keys(state=("obs", "proprio"), feature=("my", "feat"), images=[("cams", "a"), ("cams", "b")])
    td = _batch()
    td["obs", "proprio"] = td.pop(keys.STATE)
    td["cams", "a"] = td.pop(keys.IMAGE)
    td["cams", "b"] = td.pop(keys.WRIST_IMAGE)
    out = enc(td)
    assert out["my", "feat"].shape == (2, 5, enc.feature_dim)
    assert ("obs", "proprio") in enc.in_keys and enc.out_keys == [("my", "feat")]


def test_observation_encoder_errors():
    enc = _encoder()
    td = _batch()
    del td[keys.STATE]
    with pytest.raises(KeyError, match="proprio"):
        enc(td)
    with pytest.raises(KeyError, match="unknown key name"):
        enc.set_keys(pixels=keys.IMAGE)
    with pytest.raises(ValueError, match="image keys"):
        ObservationEncoder([SmallConvEncoder(out_dim=4)], image_keys=[keys.IMAGE, keys.WRIST_IMAGE])
    with pytest.raises(ValueError, match="not both"):
        ObservationEncoder(task_embedding_dim=3, num_tasks=2)


def test_mlp_encoder():
    assert MLPEncoder(4, 6, hidden=(8, 8))(torch.zeros(3, 2, 4)).shape == (3, 2, 6)


def test_observation_encoder_says_what_is_missing_on_a_wrong_object_state():
    """issue 15: the skill actor in an env without PadObservation failed with "Failed while executing module '1'"."""
    import pytest
    import torch
    from tensordict import TensorDict

    from torchrl_skills import keys
    from torchrl_skills.modules import ObservationEncoder

    enc = ObservationEncoder(state_dim=9, object_state_dim=23)
    td = TensorDict({keys.STATE: torch.zeros(2, 9), keys.OBJECT_STATE: torch.zeros(2, 10)}, [2])
    with pytest.raises(ValueError, match=r"has 10 dims, the model was built for 23.*PadObservation"):
        enc(td)
    td = TensorDict({keys.STATE: torch.zeros(2, 7), keys.OBJECT_STATE: torch.zeros(2, 23)}, [2])
    with pytest.raises(ValueError, match=r"has 7 dims.*state_dim=9"):
        enc(td)
    ok = TensorDict({keys.STATE: torch.zeros(2, 9), keys.OBJECT_STATE: torch.zeros(2, 23)}, [2])
    assert enc(ok)[keys.FEATURE].shape == (2, 32)


def test_skill_actor_error_chain_names_the_padding():
    """Through the acting chain the first error is torchrl's "Failed while executing module"; ours is its cause."""
    import pytest
    import torch
    from tensordict import TensorDict

    from torchrl_skills import keys
    from torchrl_skills.modules import make_skill_actor, make_skill_model
    from torchrl_skills.modules.skill_config import SkillModelConfig

    cfg = SkillModelConfig(num_skills=3, image_keys=(), state_dim=9, object_state_dim=23, q_hidden=8, markov_w_hidden=8)
    actor = make_skill_actor(make_skill_model(cfg))
    td = TensorDict({keys.STATE: torch.zeros(9), keys.OBJECT_STATE: torch.zeros(10),
                     keys.IS_INIT: torch.ones(1, dtype=torch.bool)}, [])
    with pytest.raises(Exception) as info:
        actor(td)
    chain, err = [], info.value
    while err is not None:
        chain.append(str(err))
        err = err.__cause__ or err.__context__
    assert any("PadObservation" in c and "has 10 dims" in c for c in chain), chain
