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
import math
import os
import typing
from pathlib import Path
from typing import Any, Sequence

__all__ = ["apply_overrides", "config_to_dict", "save_config", "parse_value", "field_docs", "describe_config", "json_safe",
           "check_numbers", "check_model_sizes"]


def parse_value(text: str, typ: Any) -> Any:
    """Parse ``text`` into ``typ`` (int, float, bool, str, Optional, list/tuple of those)."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Union:  # Optional[X]
        if text.lower() in ("none", "null"):
            return None
        inner = [a for a in args if a is not type(None)]
        return parse_value(text, inner[0])
    if origin in (list, tuple, Sequence) or typ in (list, tuple):
        body = text.strip()
        if body.startswith(("[", "(")):
            if not body.endswith(("]", ")")):
                raise ValueError(f"unbalanced brackets in {text!r}")
            body = body[1:-1]
        items = _split_top_level(body)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            elem = args[0]
        elif origin is tuple and args:
            if len(items) != len(args):
                raise ValueError(f"expected {len(args)} items for {typ}, got {len(items)} in {text!r}")
            return tuple(parse_value(s, a) for s, a in zip(items, args))
        else:
            elem = args[0] if args else None
        values = [parse_value(s, elem) if elem is not None else _parse_untyped(s) for s in items]
        return tuple(values) if (origin is tuple or typ is tuple) else values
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
        value = float(text)
        if not math.isfinite(value):
            raise ValueError(f"expected a finite number, got {text!r}")
        return value
    if typ is str or typ is Any:
        return text
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _split_top_level(body: str) -> list[str]:
    """``"a, [b, c], d"`` -> ``["a", "[b, c]", "d"]``: split on the commas outside brackets."""
    items, depth, cur = [], 0, []
    for ch in body:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
            if depth < 0:
                raise ValueError(f"unbalanced brackets in {body!r}")
        if ch == "," and depth == 0:
            items.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    if depth:
        raise ValueError(f"unbalanced brackets in {body!r}")
    items.append("".join(cur).strip())
    return [s for s in items if s]


def _parse_untyped(text: str) -> Any:
    """An element of an unannotated list / tuple: a nested bracket is a tuple, a number a number, else a string."""
    s = text.strip()
    if s.startswith(("[", "(")):
        return tuple(_parse_untyped(x) for x in _split_top_level(s[1:-1]))
    try:
        value = ast.literal_eval(s)
    except (ValueError, SyntaxError):
        return s
    return value if isinstance(value, (int, float, str, bool)) else s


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
            raise ValueError(f"override {item!r} is not of the form key=value (e.g. seed=1; `torchrl-skills <job> --help` lists the keys)")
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
    check_numbers(cfg)


def check_numbers(cfg: Any, prefix: str = "") -> None:
    """Every float of a dataclass config (fields at any depth, and the items of list / tuple fields) is finite,
    whether or not the chosen model uses the field.

    Raises:
        ValueError: the first NaN or inf found, named by its dotted field path.

    Examples:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class C:
        ...     lr: float = float("nan")
        >>> check_numbers(C())
        Traceback (most recent call last):
        ...
        ValueError: config field lr=nan is not a finite number; give a finite value
    """
    if not dataclasses.is_dataclass(cfg):
        return
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = prefix + f.name
        if dataclasses.is_dataclass(value):
            check_numbers(value, name + ".")
            continue
        items = value if isinstance(value, (list, tuple)) else [value]
        for v in items:
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"config field {name}={value!r} is not a finite number; give a finite value")


def check_model_sizes(cfg: Any, *, minimum: dict | None = None) -> None:
    """A model config's sizes are in range, used by the chosen variant or not: every int field >= 0 (or the
    ``minimum`` given for it), every int inside a tuple / list field (hidden layer widths) >= 1.

    Raises:
        ValueError: the field, its value and the range.
    """
    minimum = minimum or {}
    cls = type(cfg).__name__
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, bool):
            continue
        if isinstance(value, int):
            low = minimum.get(f.name, 0)
            if value < low:
                raise ValueError(f"{cls}.{f.name} must be >= {low}, got {value}")
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, int) and not isinstance(v, bool)
                                                                  for v in value):
            if min(value) < 1:
                raise ValueError(f"{cls}.{f.name} holds layer widths, each must be >= 1, got {list(value)}")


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


def field_docs(cls: type) -> dict[str, str]:
    """The documentation of each field of dataclass ``cls`` (and of its bases), by field name.

    Both conventions of this code base are read: ``#:`` comments above a field, and an attribute docstring (a string
    literal right below it).

    Examples:
        >>> from torchrl_skills.recipes.study_shift import EvalConfig   # ``#:`` comments
        >>> field_docs(EvalConfig)["episodes"]
        'rollouts per kept seed (Paper B: 50)'
        >>> from torchrl_skills.modules.skills.config import SkillModelConfig   # attribute docstrings
        >>> field_docs(SkillModelConfig)["num_skills"]
        'K, number of discrete skills (paper/DEPS: 10).'
    """
    import inspect
    import textwrap

    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        lines = source.splitlines()
        body = ast.parse(source).body[0].body
        for i, node in enumerate(body):
            if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
                continue
            name = node.target.id
            nxt = body[i + 1] if i + 1 < len(body) else None
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[name] = " ".join(nxt.value.value.split())
                continue
            comments, j = [], node.lineno - 2
            while j >= 0 and lines[j].strip().startswith("#:"):
                comments.insert(0, lines[j].strip()[2:].strip())
                j -= 1
            if comments:
                docs[name] = " ".join(comments)
    return docs


def describe_config(cfg: Any, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted.name, value, doc)`` of every leaf field of a (nested) dataclass config, in declaration order."""
    rows = []
    docs = field_docs(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            rows.append((name, "", docs.get(f.name, "")))
            rows.extend(describe_config(value, prefix=name + "."))
        else:
            rows.append((name, json.dumps(value, default=str), docs.get(f.name, "")))
    return rows


def json_safe(obj: Any) -> Any:
    """``obj`` with every NaN / inf float replaced by ``None``, so that ``json.dumps`` writes valid JSON."""
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
