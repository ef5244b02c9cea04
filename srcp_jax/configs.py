"""One serialisation for the typed, frozen config dataclasses.

`to_dict(cfg)`: `dataclasses.asdict` made JSON-ready (tuples as lists, a nested config by its own
`to_dict`). `from_dict(cls, d)`: the one strict loader, its inverse:

  * a key that is not a field of `cls` is refused (ValueError naming it and the class), except
    the documented `legacy` keys of older files, which are dropped;
  * a missing field takes its default, unless `required` (then only the `optional` fields may
    be missing; `MDPConfig` is read this way, so an MDP is never silently completed);
  * JSON lists become tuples where the field's type is a tuple (also inside Optional[...] and
    nested tuples), a dict becomes the nested config its field's type names (its own
    `from_dict`); the dataclass's `__post_init__` then checks the values.

`Config` is a mixin giving a dataclass `to_dict` / `from_dict` by these two functions; a class
with a rule of its own (MDPConfig: options beyond the paper are written only when set; SACConfig:
keys of older files) overrides them by calling the same functions with arguments.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Mapping, Optional


def _jsonable(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return v.to_dict() if hasattr(v, "to_dict") else to_dict(v)
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, Mapping):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def to_dict(cfg, *, omit_defaults: tuple = ()) -> dict[str, Any]:
    """JSON-ready dict of config dataclass `cfg` (module docstring). Fields named in
    `omit_defaults` are left out where they equal their default."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name in omit_defaults and v == f.default:
            continue
        out[f.name] = _jsonable(v)
    return out


def check_fields(cls, d: Mapping[str, Any]) -> None:
    """Raise ValueError naming the keys of `d` that are not fields of dataclass `cls`."""
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {unknown}")


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, getattr(types, "UnionType", None))


def _coerce(v, tp):
    """`v` as read from JSON, shaped for a field of type hint `tp` (module docstring)."""
    if v is None or tp is None:
        return v
    if _is_union(tp):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(v, inner[0]) if len(inner) == 1 else v
    if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(v, Mapping):
        return tp.from_dict(v) if hasattr(tp, "from_dict") else from_dict(tp, v)
    if (tp is tuple or typing.get_origin(tp) is tuple) and isinstance(v, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(x, args[0]) for x in v)
        if args and len(args) == len(v):
            return tuple(_coerce(x, a) for x, a in zip(v, args))
        return tuple(_coerce(x, tuple) if isinstance(x, list) else x for x in v)
    return v


def _hints(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # a hint that does not resolve: shape by the default's type instead
        return {f.name: (tuple if isinstance(f.default, tuple) else None) for f in dataclasses.fields(cls)}


def from_dict(cls, d: Mapping[str, Any], *, required: bool = False, optional: tuple = (),
              legacy: Optional[Mapping[str, str]] = None):
    """`cls(**d)` after the strict checks and JSON shaping of the module docstring. `legacy`:
    {key: why} of keys older files hold that this version drops."""
    if not isinstance(d, Mapping):
        raise TypeError(f"{cls.__name__}.from_dict expects a mapping, got {type(d).__name__}")
    d = {k: v for k, v in d.items() if k not in (legacy or {})}
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(d) - set(names))
    missing = sorted(set(names) - set(d) - set(optional)) if required else []
    if unknown or missing:
        parts = [f"unknown {cls.__name__} fields: {unknown}"] if unknown else []
        parts += [f"missing {cls.__name__} fields: {missing}"] if missing else []
        raise ValueError("; ".join(parts))
    hints = _hints(cls)
    return cls(**{k: _coerce(v, hints.get(k)) for k, v in d.items()})


class Config:
    """Mixin: `to_dict` / `from_dict` of a config dataclass by the functions above."""

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        return from_dict(cls, d)
