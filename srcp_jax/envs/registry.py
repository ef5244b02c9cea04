"""The envs by name: a frozen, typed `EnvSpec` and `make(spec) -> (train_env, eval_env)`.

A spec is what a pretraining checkpoint stores (`configs.json`'s "env": `EnvSpec.to_dict()`), so
a checkpoint's envs are rebuilt with `make(EnvSpec.from_dict(d))`. Kinds:

  * 'toy': `envs.toy_env.ToyEnv` on `toy_bank(n, seed)` banks (CPU tests and smoke runs only);
  * 'mjx': `envs.mjx_env.MJXEnv` on `trajectories.standard_set('train', n, run=train_run)`, its
    eval env on the validation set with randomisation off (the nominal model), whatever the
    training env does;
  * 'learned': `envs.learned_env.LearnedEnv` on the coarse simulator saved at `model`, with the
    same banks as 'mjx'.

Adding an env is one backend class (`envs.base.BankEnv`) and one entry of `_BUILDERS`; an MDP
ablation is an `MDPConfig` field (`EnvSpec.mdp`).

`physics_step` 'auto' is resolved once, by `EnvSpec.resolved()` (which `make` applies): 'tree' on
accelerators, 'lean' on CPU (`envs.physics_steps.default_physics_step`). A fresh run stores the
resolved spec, so its checkpoint names the step that trained it.

`to_dict` writes the env description older checkpoints hold (keys kind, train_trajectories,
eval_trajectories, mdp, and per kind: toy train_bank_seed, eval_bank_seed [, toy_dynamics];
mjx train_run, cache_dir, randomize, randomization, eval_set, physics_step; learned model,
train_run, cache_dir, eval_set), so both old and new readers load it. `from_dict` is strict
(unknown keys are refused) and reads every older form: no `mdp` -> the default MDPConfig; no
`randomization` -> the `randomize` flag alone (RandomizationConfig(enabled=randomize)); an
'mjx' description without `physics_step` -> 'lean' (the only step before it was recorded).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Optional

from srcp_jax import configs
from srcp_jax.envs import physics_steps
from srcp_jax.envs.mjx_env import RandomizationConfig
from srcp_jax.envs.toy_env import ToyDynamicsConfig
from srcp_jax.mdp import MDPConfig

# (train, eval) bank sizes when a spec names none
DEFAULT_TRAJECTORIES = {"toy": (256, 32), "mjx": (1000, 100), "learned": (1000, 20)}
_LEGACY_PHYSICS_STEP = "lean"  # 'mjx' descriptions written before the step was recorded
_KIND_KEYS = {
    "toy": ("train_bank_seed", "eval_bank_seed", "toy_dynamics"),
    "mjx": ("train_run", "cache_dir", "randomize", "randomization", "eval_set", "physics_step"),
    "learned": ("model", "train_run", "cache_dir", "eval_set"),
}


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Which env, on which trajectory banks, with which MDP (module docstring)."""

    kind: str = "toy"
    train_trajectories: Optional[int] = None  # None: DEFAULT_TRAJECTORIES[kind]
    eval_trajectories: Optional[int] = None
    mdp: MDPConfig = MDPConfig()
    # toy
    train_bank_seed: int = 0
    eval_bank_seed: int = 1
    toy_dynamics: ToyDynamicsConfig = ToyDynamicsConfig()
    # mjx, learned
    train_run: int = 0  # training set of run r (seed TRAIN_SEED_BASE + r)
    cache_dir: Optional[str] = "data/trajectories"
    eval_set: str = "validation"  # never the test set
    # mjx
    randomization: RandomizationConfig = RandomizationConfig()
    physics_step: str = "auto"  # 'auto' | 'lean' | 'tree' | 'mjx'
    # learned
    model: Optional[str] = None  # coarse-simulator directory (experiments/fit_dynamics.py)

    def __post_init__(self):
        if self.kind not in _BUILDERS:
            raise ValueError(f"EnvSpec.kind must be one of {tuple(_BUILDERS)}, got {self.kind!r}")
        n_train, n_eval = DEFAULT_TRAJECTORIES[self.kind]
        if self.train_trajectories is None:
            object.__setattr__(self, "train_trajectories", n_train)
        if self.eval_trajectories is None:
            object.__setattr__(self, "eval_trajectories", n_eval)
        for name in ("train_trajectories", "eval_trajectories"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"EnvSpec.{name} must be a positive int, got {v!r}")
        if self.eval_set != "validation":
            raise ValueError(f"EnvSpec.eval_set must be 'validation' (never the test set), got {self.eval_set!r}")
        if self.physics_step not in ("auto",) + physics_steps.PHYSICS_STEPS:
            raise ValueError(f"EnvSpec.physics_step must be 'auto' or one of {physics_steps.PHYSICS_STEPS}, "
                             f"got {self.physics_step!r}")
        if self.kind != "mjx" and self.physics_step != "auto":
            raise ValueError(f"EnvSpec.physics_step applies to kind 'mjx' only, got kind {self.kind!r}")
        if self.kind != "mjx" and self.randomization != RandomizationConfig():
            raise ValueError(f"EnvSpec.randomization (env.* overrides) applies to kind 'mjx' only, "
                             f"got kind {self.kind!r}")
        if self.kind == "learned" and not self.model:
            raise ValueError("EnvSpec kind 'learned' needs model (a coarse-simulator directory)")

    def resolved(self) -> "EnvSpec":
        """The spec with physics_step 'auto' resolved on this backend (unchanged otherwise)."""
        if self.kind != "mjx" or self.physics_step != "auto":
            return self
        return dataclasses.replace(self, physics_step=physics_steps.resolve_physics_step("auto"))

    # -- serialisation ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON env description (module docstring: the keys older checkpoints hold)."""
        d = {"kind": self.kind, "train_trajectories": self.train_trajectories,
             "eval_trajectories": self.eval_trajectories, "mdp": self.mdp.to_dict()}
        for k in _KIND_KEYS[self.kind]:
            if k == "randomize":
                d[k] = self.randomization.enabled
            elif k == "toy_dynamics":
                if self.toy_dynamics != ToyDynamicsConfig():
                    d[k] = configs.to_dict(self.toy_dynamics)
            elif k in ("randomization",):
                d[k] = self.randomization.to_dict()
            else:
                d[k] = getattr(self, k)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EnvSpec":
        """Inverse of `to_dict`; also reads every older env description (module docstring)."""
        d = dict(d)
        kind = d.get("kind", "toy")
        if kind not in _KIND_KEYS:
            raise ValueError(f"EnvSpec.kind must be one of {tuple(_KIND_KEYS)}, got {kind!r}")
        randomize = d.pop("randomize", None)
        if "randomization" not in d and randomize is not None:
            d["randomization"] = {"enabled": bool(randomize)}
        if kind == "mjx" and "physics_step" not in d:
            d["physics_step"] = _LEGACY_PHYSICS_STEP
        return configs.from_dict(cls, d)

    from_env_info = from_dict  # the name of an env description in checkpoints and summaries


def _banks(spec: EnvSpec):
    from srcp_jax import trajectories as trj  # noqa: PLC0415 (IK and caches only when needed)

    train = trj.standard_set("train", n=spec.train_trajectories, cache_dir=spec.cache_dir, run=spec.train_run)
    val = trj.standard_set(spec.eval_set, n=spec.eval_trajectories, cache_dir=spec.cache_dir)
    return train, val


def _make_toy(spec: EnvSpec):
    from srcp_jax.envs.toy_env import ToyEnv, toy_bank  # noqa: PLC0415

    kw = {"mdp_cfg": spec.mdp, "dynamics": spec.toy_dynamics}
    return (ToyEnv(*toy_bank(spec.train_trajectories, spec.train_bank_seed), **kw),
            ToyEnv(*toy_bank(spec.eval_trajectories, spec.eval_bank_seed), **kw))


def _make_mjx(spec: EnvSpec):
    from srcp_jax.envs.mjx_env import MJXEnv  # noqa: PLC0415

    train, val = _banks(spec)
    env = MJXEnv(train.q, train.qd, train.lengths, mdp_cfg=spec.mdp, randomization=spec.randomization,
                 physics_step=spec.physics_step)
    # evaluation always on the NOMINAL model (randomisation off), whatever the training env does
    eval_env = MJXEnv(val.q, val.qd, val.lengths, mdp_cfg=spec.mdp, randomization=RandomizationConfig(enabled=False),
                      physics_step=spec.physics_step)
    return env, eval_env


def _make_learned(spec: EnvSpec):
    from srcp_jax import coarse_sim as cs  # noqa: PLC0415
    from srcp_jax.envs.learned_env import LearnedEnv  # noqa: PLC0415

    model = cs.load(spec.model)
    train, val = _banks(spec)
    return (LearnedEnv.from_trajectory_set(model, train, mdp_cfg=spec.mdp),
            LearnedEnv.from_trajectory_set(model, val, mdp_cfg=spec.mdp))


_BUILDERS: dict[str, Callable[[EnvSpec], tuple]] = {"toy": _make_toy, "mjx": _make_mjx, "learned": _make_learned}
KINDS = tuple(_BUILDERS)


def make(spec: EnvSpec):
    """(train env, eval env) of a spec, physics_step 'auto' resolved (`EnvSpec.resolved`)."""
    spec = spec.resolved()
    return _BUILDERS[spec.kind](spec)


def build_envs(env_info: Mapping[str, Any]):
    """(train env, eval env) from an env description dict (a checkpoint's `env`)."""
    return make(EnvSpec.from_dict(env_info))


def resolve_physics_step(name: Optional[str]) -> str:
    """The physics step a fresh MJX run records: 'auto' (or None) -> the step it runs on this backend."""
    return physics_steps.resolve_physics_step(name)
