"""argparse value types shared by the experiment scripts: each names what is wrong."""

from __future__ import annotations

import argparse

import numpy as np


def _number(s: str, cast):
    try:
        return cast(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {'an integer' if cast is int else 'a number'}: {s!r}") from None


def bounded(cast=float, *, low=0.0, strict=False, what="value"):
    """A parser of finite numbers >= low (> low when strict)."""

    def parse(s: str):
        v = _number(s, cast)
        if not np.isfinite(v) or (v <= low if strict else v < low):
            rel = ">" if strict else ">="
            raise argparse.ArgumentTypeError(f"{what} must be finite and {rel} {low:g}, got {s}")
        return v

    return parse


non_negative_float = bounded(float, what="payload (kg)")
positive_float = bounded(float, strict=True, what="value")
gain_float = bounded(float, what="gain")
positive_int = bounded(int, low=0, strict=True, what="count")
non_negative_int = bounded(int, what="count")
