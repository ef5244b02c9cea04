"""Kept for scripts that still import `cli_types` by file name; the parser lives in `srcp_jax.cli`."""

from srcp_jax.cli import *  # noqa: F401,F403
from srcp_jax.cli import apply_overrides, bounded, field_types, parse_field_value  # noqa: F401
