from dataclasses import dataclass, field
from typing import List, Optional

import pytest

from torchrl_skills.utils.config import apply_overrides, config_to_dict, save_config


@dataclass
class Train:
    """Training section."""

    epochs: int = 1
    lr: float = 1e-3
    resume: bool = True
    tasks: List[str] = field(default_factory=lambda: ["a"])
    limit: Optional[int] = None

    def __post_init__(self):
        if self.epochs < 1:
            raise ValueError(f"train.epochs must be >= 1, got {self.epochs}")


@dataclass
class Cfg:
    train: Train = field(default_factory=Train)
    name: str = "run"


def test_overrides_parse_each_type():
    cfg = apply_overrides(Cfg(), ["train.epochs=3", "train.lr=0.5", "train.resume=false",
                                  "train.tasks=[x,y]", "train.limit=7", "name=abc"])
    assert (cfg.train.epochs, cfg.train.lr, cfg.train.resume) == (3, 0.5, False)
    assert cfg.train.tasks == ["x", "y"] and cfg.train.limit == 7 and cfg.name == "abc"
    assert apply_overrides(cfg, ["train.limit=none"]).train.limit is None


def test_unknown_key_lists_valid_fields():
    with pytest.raises(KeyError, match=r"train has no field 'epoch'.*'epochs'"):
        apply_overrides(Cfg(), ["train.epoch=3"])


def test_bad_value_and_form():
    with pytest.raises(ValueError, match="train.resume=maybe"):
        apply_overrides(Cfg(), ["train.resume=maybe"])
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides(Cfg(), ["train.epochs"])
    with pytest.raises(ValueError, match="config section"):
        apply_overrides(Cfg(), ["train=3"])


def test_overrides_are_revalidated():
    with pytest.raises(ValueError, match="train.epochs must be >= 1"):
        apply_overrides(Cfg(), ["train.epochs=0"])


def test_save_config_is_json_and_atomic(tmp_path):
    path = save_config(Cfg(), tmp_path / "run" / "config.json")
    assert path.read_text().startswith("{")
    assert not list(path.parent.glob("*.tmp"))
    assert config_to_dict(Cfg())["train"]["epochs"] == 1


def test_nested_lists_parse_as_nested_tuples_not_characters():
    """The documented override ``model.image_keys=[[observation,image]]`` (issue 15: it became single characters)."""
    from torchrl_skills.recipes.cli import make_config
    from torchrl_skills.utils.config import parse_value

    cfg = make_config("pretrain-skills", "cpu", ["model.image_keys=[[observation,image],[observation,wrist_image]]"])
    assert cfg.model.image_keys == (("observation", "image"), ("observation", "wrist_image"))
    assert parse_value("[1, [2, 3], x]", tuple) == (1, (2, 3), "x")
    assert parse_value("[]", tuple) == ()
    with pytest.raises(ValueError, match="unbalanced"):
        parse_value("[[a,b]", tuple)
