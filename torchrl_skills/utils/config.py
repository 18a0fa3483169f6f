"""Typed recipe configs: presets, ``key=value`` overrides, and saving the resolved config.

A recipe config is a (nested) dataclass. Presets are plain functions returning a config;
overrides are strings like ``train.epochs=3`` or ``env.cameras=[agentview,robot0_eye_in_hand]``.
Unknown keys raise instead of being silently dropped.

Examples:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Train:
    ...     epochs: int = 1
    ...     lr: float = 1e-3
    >>> @dataclass
    ... class Cfg:
    ...     train: Train = field(default_factory=Train)
    ...     name: str = "run"
    >>> cfg = apply_overrides(Cfg(), ["train.epochs=3", "name=abc"])
    >>> cfg.train.epochs, cfg.name
    (3, 'abc')
"""
from __future__ import annotations

import ast
import dataclasses
import json
import os
import typing
from pathlib import Path
from typing import Any, Sequence

__all__ = ["apply_overrides", "config_to_dict", "save_config", "parse_value"]


def parse_value(text: str, typ: Any) -> Any:
    """Parse ``text`` into ``typ`` (int, float, bool, str, Optional, list/tuple of those)."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Union:  # Optional[X]
        if text.lower() in ("none", "null"):
            return None
        inner = [a for a in args if a is not type(None)]
        return parse_value(text, inner[0])
    if origin in (list, tuple, Sequence):
        body = text.strip()
        if body.startswith(("[", "(")):
            body = body[1:-1]
        items = [s.strip() for s in body.split(",") if s.strip()]
        elem = args[0] if args else str
        values = [parse_value(s, elem) for s in items]
        return tuple(values) if origin is tuple else values
    if typ is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean (true/false), got {text!r}")
    if typ is int:
        return int(text)
    if typ is float:
        return float(text)
    if typ is str or typ is Any:
        return text
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _resolve_type(node: Any, name: str) -> Any:
    """The field's type; falls back to the current value's type when annotations can't be resolved."""
    try:
        return typing.get_type_hints(type(node))[name]
    except (NameError, TypeError):
        value = getattr(node, name)
        if isinstance(value, (list, tuple)):
            elem = type(value[0]) if value else str
            return list[elem] if isinstance(value, list) else tuple[elem, ...]
        return type(value) if value is not None else Any


def apply_overrides(cfg: Any, overrides: Sequence[str]) -> Any:
    """Apply ``a.b=value`` overrides to a dataclass config in place and re-validate it.

    Raises:
        KeyError: a key that the config does not have (the valid keys are listed).
        ValueError: a value that does not parse as the field's type.
    """
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value (e.g. train.epochs=3)")
        path, text = item.split("=", 1)
        parts = path.strip().split(".")
        node = cfg
        for depth, part in enumerate(parts):
            fields = {f.name: f for f in dataclasses.fields(node)}
            if part not in fields:
                where = ".".join(parts[:depth]) or "<root>"
                raise KeyError(
                    f"unknown config key {path!r}: {where} has no field {part!r} "
                    f"(valid: {sorted(fields)})"
                )
            if depth == len(parts) - 1:
                typ = _resolve_type(node, part)
                if dataclasses.is_dataclass(getattr(node, part)):
                    raise ValueError(f"{path!r} is a config section; set one of its fields, e.g. {path}.<field>=...")
                try:
                    value = parse_value(text, typ)
                except ValueError as err:
                    raise ValueError(f"override {item!r}: {err}") from None
                setattr(node, part, value)
            else:
                node = getattr(node, part)
    _revalidate(cfg)
    return cfg


def _revalidate(cfg: Any) -> None:
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            _revalidate(value)
    post = getattr(cfg, "__post_init__", None)
    if post is not None:
        post()


def config_to_dict(cfg: Any) -> dict:
    """A JSON-friendly dict of a dataclass config."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def save_config(cfg: Any, path: str | os.PathLike) -> Path:
    """Write the resolved config as JSON, atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(config_to_dict(cfg), indent=2, sort_keys=True))
    os.replace(tmp, path)
    return path
