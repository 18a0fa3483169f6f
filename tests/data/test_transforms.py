"""Sample-time transforms: uint8 -> float images, language from the task table."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_skills import keys
from torchrl_skills.data import AttachLanguage, ImageToFloat, image_transform


def test_image_to_float_values_resize_missing_keys():
    x = torch.randint(0, 256, (2, 3, 3, 8, 8), dtype=torch.uint8)
    td = TensorDict({keys.IMAGE: x.clone()}, [2, 3])
    out = image_transform()(td)  # WRIST_IMAGE absent: skipped
    torch.testing.assert_close(out[keys.IMAGE], x.float() / 255)
    small = ImageToFloat([keys.IMAGE], size=(4, 6))(TensorDict({keys.IMAGE: x.clone()}, [2, 3]))
    assert small[keys.IMAGE].shape == (2, 3, 3, 4, 6)
    # antialiased downsampling of a constant image stays constant
    const = torch.full((1, 3, 8, 8), 51, dtype=torch.uint8)
    torch.testing.assert_close(ImageToFloat(size=4)(TensorDict({keys.IMAGE: const}, [1]))[keys.IMAGE],
                               torch.full((1, 3, 4, 4), 0.2))
    with pytest.raises(TypeError, match="has dtype torch.float32; expected uint8"):
        ImageToFloat()(TensorDict({keys.IMAGE: torch.zeros(1, 3, 4, 4)}, [1]))
    with pytest.raises(ValueError, match="size must be"):
        ImageToFloat(size=(0, 3))


def test_attach_language_per_row_and_mixed():
    table = {0: "open", 1: "close", 2: "push"}
    uniform = TensorDict({keys.TASK_ID: torch.tensor([[0, 0, 0], [2, 2, 2]]).unsqueeze(-1)}, [2, 3])
    assert AttachLanguage(table)(uniform)[keys.LANGUAGE].tolist() == [["open"] * 3, ["push"] * 3]
    mixed = TensorDict({keys.TASK_ID: torch.tensor([[0, 1], [1, 2]]).unsqueeze(-1)}, [2, 2])
    assert AttachLanguage(table)(mixed)[keys.LANGUAGE].tolist() == [["open", "close"], ["close", "push"]]
    flat = TensorDict({keys.TASK_ID: torch.tensor([[1], [0]])}, [2])
    assert AttachLanguage(table)(flat)[keys.LANGUAGE].tolist() == ["close", "open"]
    with pytest.raises(KeyError, match=r"task ids \[7\] are not in the task table \[0, 1, 2\]"):
        AttachLanguage(table)(TensorDict({keys.TASK_ID: torch.tensor([[7]])}, [1]))
