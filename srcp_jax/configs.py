"""Shared helper of the typed configs' `from_dict`: refuse keys the dataclass does not have."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping


def check_fields(cls, d: Mapping[str, Any]) -> None:
    """Raise ValueError naming the keys of `d` that are not fields of dataclass `cls`."""
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {unknown}")
