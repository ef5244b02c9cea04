"""One serialisation for the typed configs (srcp_jax/configs.py): round trips, the strict loader's
rules (unknown keys refused, legacy keys dropped, required fields, JSON lists as tuples, nested
configs), and SACConfig's range checks with one-line errors naming the field."""

from __future__ import annotations

import dataclasses
import json
from typing import Optional

import pytest

from srcp_jax import configs, mdp
from srcp_jax.agents import sac
from srcp_jax.coarse_sim import CoarseSimConfig
from srcp_jax.controller import ControllerConfig
from srcp_jax.ilc import ILCConfig
from srcp_jax.model import ArmParams
from srcp_jax.physics_fit import FitConfig, ParamSpace
from srcp_jax.training.online_state import OnlineConfig
from srcp_jax.training.pretrain import PretrainConfig
from srcp_jax.trajectories import TrajectoryConfig


@pytest.mark.parametrize("cfg", [sac.SACConfig(actor_hidden_sizes=(32, 16)), PretrainConfig(lr_period_updates=7),
                                 OnlineConfig(batch_size=64), mdp.MDPConfig(correct_velocity=False), ArmParams(),
                                 ControllerConfig(), CoarseSimConfig(), TrajectoryConfig(), ILCConfig(), FitConfig(), ParamSpace()],
                         ids=lambda c: type(c).__name__)
def test_every_config_round_trips_through_json(cfg):
    d = json.loads(json.dumps(cfg.to_dict()))
    assert type(cfg).from_dict(d) == cfg


def test_to_dict_is_asdict_made_json_ready():
    cfg = sac.SACConfig()
    d = cfg.to_dict()
    # every field, except the options beyond the paper at their defaults (so the paper's hash holds)
    assert d == {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()
                 if k not in sac.OPTION_FIELDS}
    assert d["actor_hidden_sizes"] == [80, 80]
    assert sac.SACConfig(actor_delay_updates=5).to_dict()["actor_delay_updates"] == 5


@dataclasses.dataclass(frozen=True)
class _Leaf(configs.Config):
    a: int = 1
    pair: tuple[float, float] = (0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class _Tree(configs.Config):
    leaf: _Leaf = _Leaf()
    rows: tuple[tuple[str, float], ...] = ()
    maybe: Optional[tuple] = None


def test_strict_loader_rules():
    t = _Tree.from_dict({"leaf": {"a": 2, "pair": [1, 2]}, "rows": [["x", 0.5]], "maybe": [[1, 2], 3]})
    assert t == _Tree(_Leaf(2, (1, 2)), (("x", 0.5),), ((1, 2), 3))
    assert _Tree.from_dict({}) == _Tree()  # missing fields take their defaults
    with pytest.raises(ValueError, match=r"unknown _Tree fields: \['bogus'\]"):
        _Tree.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match=r"missing _Leaf fields: \['pair'\]"):
        configs.from_dict(_Leaf, {"a": 1}, required=True)
    assert configs.from_dict(_Leaf, {"a": 1}, required=True, optional=("pair",)) == _Leaf(1)
    assert configs.from_dict(_Leaf, {"a": 3, "old": 0}, legacy={"old": "dropped"}) == _Leaf(3)
    assert configs.to_dict(_Leaf(), omit_defaults=("pair",)) == {"a": 1}


def test_sac_config_of_older_files_loads_without_utd():
    d = sac.SACConfig().to_dict()
    assert "utd" not in d
    assert sac.SACConfig.from_dict({**d, "utd": 1}) == sac.SACConfig()  # a documented legacy key
    with pytest.raises(ValueError, match="unknown SACConfig fields"):
        sac.SACConfig.from_dict({**d, "batchsize": 1})


def test_sac_config_of_older_files_loads_without_the_loop_fields():
    """batch_size, replay_capacity, learning_starts moved to OnlineConfig / PretrainConfig: a
    SACConfig dict that still holds them loads, and they are no SACConfig fields any more."""
    d = sac.SACConfig().to_dict()
    assert not set(sac.LOOP_FIELDS) & set(d)
    old = {**d, "batch_size": 4096, "replay_capacity": 2_097_152, "learning_starts": 50_000}
    assert sac.SACConfig.from_dict(old) == sac.SACConfig()
    with pytest.raises(TypeError):
        sac.SACConfig(batch_size=128)
    # the online defaults, as SACConfig's were: the paper's minibatch 128
    o = OnlineConfig()
    assert (o.batch_size, o.replay_capacity, o.learning_starts) == (128, 100_000, 1000)


@pytest.mark.parametrize("field,value,msg", [
    ("discount", 1.0, r"SACConfig.discount must be in \[0, 1\)"),
    ("discount", -0.1, r"SACConfig.discount must be in \[0, 1\)"),
    ("tau", 0.0, r"SACConfig.tau must be in \(0, 1\]"),
    ("tau", 1.5, r"SACConfig.tau must be in \(0, 1\]"),
    ("obs_size", -1, "SACConfig.obs_size must be a positive integer"),
    ("lr_min", 0.0, "SACConfig.lr_min must be a finite number > 0"),
    ("lr_max", float("nan"), "SACConfig.lr_max must be a finite number > 0"),
    ("lr_period_updates", 0, "SACConfig.lr_period_updates must be a positive integer"),
    ("target_update_period", 0, "SACConfig.target_update_period must be a positive integer"),
    ("init_temperature", -1.0, "SACConfig.init_temperature must be a finite number > 0"),
    ("adam_b2", 1.0, r"SACConfig.adam_b2 must be in \[0, 1\)"),
    ("sample_eps", 0.5, r"SACConfig.sample_eps must be in \(0, 0.5\)"),
    ("actor_hidden_sizes", (64, 0), "SACConfig.actor_hidden_sizes must be positive layer widths"),
    ("target_entropy", float("inf"), "SACConfig.target_entropy must be None or finite"),
])
def test_sac_config_range_checks_name_the_field(field, value, msg):
    with pytest.raises(ValueError, match=msg) as e:
        sac.SACConfig(**{field: value})
    assert "\n" not in str(e.value)


def test_sac_config_lr_max_not_below_lr_min_and_defaults_pass():
    with pytest.raises(ValueError, match="SACConfig.lr_max must be >= lr_min"):
        sac.SACConfig(lr_min=1e-3, lr_max=1e-4)
    sac.SACConfig(discount=0.0, tau=1.0)  # the closed ends are allowed


@pytest.mark.parametrize("field,value,msg", [
    ("batch_size", 0, "batch_size must be a positive int"),
    ("replay_capacity", 0, "replay_capacity must be a positive int"),
    ("learning_starts", -1, "learning_starts must be an int >= 0"),
])
def test_online_config_checks_the_loop_fields(field, value, msg):
    with pytest.raises(ValueError, match=msg) as e:
        OnlineConfig(**{field: value})
    assert "\n" not in str(e.value)
    assert OnlineConfig(learning_starts=0).learning_starts == 0
