"""argparse value types and `--override PREFIX.FIELD=VALUE` parsing shared by every CLI
(experiments/*.py, benchmarks/*.py); each error names what is wrong."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing

import numpy as np


def one_line(x) -> str:
    """A message (an exception's text, say) on one line: whitespace runs become one space."""
    return " ".join(str(x).split())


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


def field_types(cls) -> dict[str, typing.Any]:
    """Field name -> resolved type hint of a config dataclass (what `parse_field_value` parses)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def parse_field_value(raw: str, tp, key: str):
    """An `--override key=value` string as a value of type hint `tp`: bool, int, float, str,
    Optional[...] ('none'), tuples (comma-separated). ValueError naming the key otherwise."""
    s = raw.strip()
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, getattr(types, "UnionType", None)):
        if s.lower() == "none" and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return parse_field_value(s, inner[0], key)
    if tp is bool:
        if s.lower() in ("true", "1", "yes"):
            return True
        if s.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"--override {key}={raw}: expected true/false")
    if tp is int:
        try:
            f = float(s)
        except ValueError:
            raise ValueError(f"--override {key}={raw}: expected an integer") from None
        if not f.is_integer():
            raise ValueError(f"--override {key}={raw}: expected an integer")
        return int(f)
    if tp is float:
        try:
            return float(s)
        except ValueError:
            raise ValueError(f"--override {key}={raw}: expected a number") from None
    if tp is str:
        return s
    if origin is tuple:
        elem = args[0] if args else float
        return tuple(parse_field_value(x, elem, key) for x in s.split(",") if x.strip())
    raise ValueError(f"--override {key}: unsupported field type {tp}")


def apply_overrides(pairs, cfgs: dict, refuse: dict | None = None, aliases: dict | None = None):
    """`--override PREFIX.FIELD=VALUE` for every CLI. cfgs: prefix -> config dataclass instance
    (e.g. 'sac', 'pretrain', 'online', 'mdp', 'env'); a key without prefix goes to the first config
    that has the field. refuse: {'prefix.field': why} for keys a CLI does not take (checked before
    the field exists); aliases: {'old.key': 'prefix.field'} for keys of fields that moved (same
    meaning, applied and reported under the new key). Returns (updated cfgs, {prefix.field: value});
    ValueError naming the key (and the valid keys)."""
    out, applied = dict(cfgs), {}
    refuse, aliases = refuse or {}, aliases or {}
    for item in pairs:
        if "=" not in item:
            raise ValueError(f"--override expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if key in refuse:
            raise ValueError(f"--override {key}: {refuse[key]}")
        typed, key = key, aliases.get(key, key)
        prefix, _, name = key.rpartition(".")
        has = lambda p: any(f.name == name for f in dataclasses.fields(out[p]))  # noqa: E731
        targets = [prefix] if prefix else [p for p in out if has(p)]
        if not targets or targets[0] not in out or not has(targets[0]):
            known = "; ".join(f"{p}.{{{','.join(f.name for f in dataclasses.fields(c))}}}" for p, c in out.items())
            raise ValueError(f"--override: unknown key {key!r}; valid keys: {known}")
        p = targets[0]
        if f"{p}.{name}" in refuse:
            raise ValueError(f"--override {p}.{name}: {refuse[f'{p}.{name}']}")
        v = parse_field_value(value, field_types(type(out[p]))[name], typed)
        try:
            out[p] = dataclasses.replace(out[p], **{name: v})
        except (TypeError, ValueError) as e:
            raise ValueError(f"--override {typed}={value}: {e}") from None
        applied[f"{p}.{name}"] = v
    return out, applied


# The loops' data-flow fields, OnlineConfig's and PretrainConfig's (`sac.LOOP_FIELDS`, repeated so
# that this module imports no jax).
LOOP_FIELDS = ("batch_size", "replay_capacity", "learning_starts")
# The online CLI's older `sac.` spellings of them: same meaning, applied as `online.`.
ONLINE_ALIASES = {f"sac.{k}": f"online.{k}" for k in LOOP_FIELDS}
# `sac.` keys that pretraining takes from PretrainConfig: the loop fields, and the LR period
# (`training.pretrain.resolve_sac_config` writes PretrainConfig's into the trained SACConfig).
PRETRAIN_SHARED_FIELDS = (*LOOP_FIELDS, "lr_period_updates")


def apply_pretrain_overrides(sac_cfg, pcfg, overrides, mdp_cfg=None, env_cfg=None):
    """`--override` for pretraining (`apply_overrides` with the prefixes pretrain., sac. and, when
    `mdp_cfg` / `env_cfg` (MDPConfig, RandomizationConfig) are given, mdp. and env.).
    Returns (sac_cfg, pcfg, applied), or with mdp_cfg / env_cfg given (sac_cfg, pcfg, mdp_cfg,
    env_cfg, applied); ValueError on bad input. `sac.` keys of PRETRAIN_SHARED_FIELDS are refused:
    in pretraining they are PretrainConfig's."""
    full = mdp_cfg is not None or env_cfg is not None
    if full and (mdp_cfg is None or env_cfg is None):
        raise TypeError("apply_pretrain_overrides: give both mdp_cfg and env_cfg, or neither")
    cfgs = {"pretrain": pcfg, "sac": sac_cfg}
    if full:
        cfgs.update(mdp=mdp_cfg, env=env_cfg)
    refuse = {f"sac.{k}": f"in pretraining {k} is PretrainConfig's (use pretrain.{k}=...)"
              for k in PRETRAIN_SHARED_FIELDS}
    bad = [o for o in overrides if o.split("=", 1)[0].strip().split(".", 1)[0] in ("mdp", "env")]
    if bad and not full:
        raise ValueError(f"--override {bad[0].split('=', 1)[0].strip()}: not available here")
    cfgs, applied = apply_overrides(overrides, cfgs, refuse)
    if cfgs["sac"].actor_bc_weight > 0 and cfgs["sac"].actor_bc_target == "init":
        raise ValueError("--override sac.actor_bc_target=init: the anchor is an online run's first actor; "
                         "pretraining has none (use actor_bc_target=replay)")
    if full:
        return cfgs["sac"], cfgs["pretrain"], cfgs["mdp"], cfgs["env"], applied
    return cfgs["sac"], cfgs["pretrain"], applied


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The description as written; each option's default after its help (flags, lists and options
    whose default is None say in their help what the default is). Shared by every CLI."""

    def _get_help_string(self, action):
        if action.default is None or action.nargs == 0 or action.default == []:
            return action.help
        return super()._get_help_string(action)


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (no usage block)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")
