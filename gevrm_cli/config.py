"""Typed stage configs loaded from YAML recipes with ``--set a.b=c`` overrides.

One loader for every stage: unknown keys are an error (a misspelled option is never silently
ignored), values are coerced to the dataclass field types, and the resolved config is written
next to every output. Defaults live only in the dataclasses.

    cfg = load_config(PolicyTrainConfig, "recipes/minicalvin/policy.yaml", ["optim.lr=1e-4"])
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import yaml

from gevrm_cli.errors import ConfigError

T = TypeVar("T")


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, field: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        last: Exception | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, field)
            except ConfigError as e:
                last = e
        raise last or ConfigError(field, value, f"expected {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(field, value, f"must be one of {list(args)}")
        return value
    if _is_dataclass_type(tp):
        if isinstance(tp, type) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(field, value, f"expected a mapping for {tp.__name__}")
        return from_dict(tp, value, prefix=field + ".")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v for v in value.replace("[", "").replace("]", "").split(",") if v.strip() != ""]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(field, value, "expected a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(field, value, f"expected {len(args)} values")
            return tuple(_coerce(v, a, field) for v, a in zip(value, args))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, field) for v in value]
        return tuple(out) if origin is tuple else out
    if isinstance(value, dict) and origin is not dict and tp is not dict:
        raise ConfigError(field, value, f"{field.rsplit('.', 1)[-1]} is not a section")
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(field, value, "expected a mapping")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ConfigError(field, value, "expected true/false")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(field, value, "expected an integer")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(field, value, "expected an integer") from None
        if f != int(f):
            raise ConfigError(field, value, "expected an integer")
        return int(f)
    if tp is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(field, value, "expected a number") from None
    if tp is str:
        if isinstance(value, (dict, list)):
            raise ConfigError(field, value, "expected a string")
        return str(value)
    if tp is Path:
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from a (nested) mapping; unknown keys raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            prefix + unknown[0], data[unknown[0]], f"unknown key (known: {', '.join(sorted(fields))})"
        )
    kwargs = {k: _coerce(_onto_default(fields[k], v), hints[k], prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(prefix.rstrip(".") or cls.__name__, data, str(e)) from None


def _onto_default(f: dataclasses.Field, value: Any) -> Any:
    """A partial mapping for a field whose default is a dataclass overrides only the keys it names:
    the rest keep that default's values (the default may differ from the nested class's own, e.g.
    a policy's ``train`` block with Adam eps 1e-8 where ``TrainConfig`` says 1e-15)."""
    if not isinstance(value, dict):
        return value
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        default = f.default_factory()  # type: ignore[misc]
    else:
        default = f.default
    if not (dataclasses.is_dataclass(default) and not isinstance(default, type)):
        return value
    return deep_merge(to_dict(default), value)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass → plain dict (paths as strings) for YAML/JSON."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def parse_overrides(overrides: list[str] | None) -> dict[str, Any]:
    """``["optim.lr=1e-4", "model.depth=2"]`` → nested dict, values parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError("--set", item, "expected key=value (e.g. optim.lr=1e-4)")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            value = raw
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError("--set", item, f"{p} is not a section")
        node[parts[-1]] = value
    return out


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def read_recipe(path: str | Path) -> dict[str, Any]:
    """Read a YAML recipe (safe loader). A recipe may ``inherit: other.yaml`` (relative path)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("--recipe", str(path), "file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError("--recipe", str(path), f"not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError("--recipe", str(path), "top level must be a mapping")
    parent = data.pop("inherit", None)
    if parent:
        data = deep_merge(read_recipe(path.parent / parent), data)
    return data


def load_config(
    cls: type[T],
    recipe: str | Path | None = None,
    overrides: list[str] | None = None,
    normalize: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    **fixed: Any,
) -> T:
    """Recipe YAML, then ``--set`` overrides, then explicit keyword values (from CLI options).

    ``normalize`` reshapes the merged recipe + ``--set`` mapping before the options apply (e.g. an
    eval recipe's ``policy:`` block). An option whose value would replace a section the recipe or
    ``--set`` wrote is refused, so a ``--set a.b=c`` is applied or refused, never dropped."""
    data: dict[str, Any] = read_recipe(recipe) if recipe else {}
    data = deep_merge(data, parse_overrides(overrides))
    if normalize is not None:
        data = normalize(data)
    given = {k: v for k, v in fixed.items() if v is not None}
    for k, v in given.items():
        if isinstance(data.get(k), dict) and not isinstance(v, dict):
            sub = next(iter(data[k]), "")
            raise ConfigError(f"{k}.{sub}", data[k][sub] if sub else None, f"{k} is not a section")
    data = deep_merge(data, given)
    return from_dict(cls, data)


def save_config(cfg: Any, path: str | Path) -> Path:
    from gevrm_cli.utils import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    return path
