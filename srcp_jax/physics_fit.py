"""Physics-based coarse simulator: the nominal flexible-arm model with its physical parameters fitted
to real-robot data (beyond the paper, which only fits a neural forward model).

One file on purpose: the fitted simulator's parameter space, simulator and fit share one
parameterisation.

Parameterisation (`ParamSpace`). Every free parameter is a *log-scale factor* x on a nominal
`ArmParams` field (value = nominal * exp(x)), except the S1 spring reference, which is an additive
shift in rad. Groups (all optional; `DEFAULT_GROUPS` frees them all):

    sea_stiffness (7), sea_damping (7), motor_viscous (7), motor_coulomb (7), rotor_inertia (7),
    link_mass (1: one scale for all 8 link/hand masses and inertias; 8 with per_link_mass),
    s1_spring_stiffness (1), s1_spring_ref (1, shift)

x = 0 is the nominal model. The command latency (inner 1 ms steps) is an integer chosen on a grid.
Bounds (`GROUP_BOUNDS`) are engineering judgement, wide enough for any plausible mismatch and
narrow enough that the 1 ms Euler integration stays stable (stiffness / rotor inertia within
x2 keep omega*dt <= 1 for the fastest mode); nothing is taken from the real robot's hidden
distribution.

Simulator (`PhysicsSim`). A CPU MuJoCo model built with `model.build_mjcf(params)` ('rotor'
construction), driven by the same vendor ID controller as `real_robot.RealRobot`: the same reset
(static equilibrium, then 0.3 s holding q0), the same hardware-side clip of the commands, the same
Hermite segments with the latency (`controller.segment_reference`), the same feed-forward
(`controller.feedforward_cpu` on the nominal rigid model), the same PD law and effort clip, the same
smooth Coulomb friction. Without encoder noise and safety layer. With latency 0 it reproduces
`RealRobot(hidden_seed=None, base_params=params)` (tests check 1e-9). The feed-forward depends on
the commands only, not on the fitted parameters, so it is precomputed once per (trajectory,
latency) as `base = ff + Kp q_i + Kd qd_i` and the inner loop is `tau = clip(base - Kp q - Kd qd)`
(about 0.4 ms per 50 ms control step instead of 1.2 ms). `PhysicsSim` also has the robot interface
(`reset(q0)`, `step(q_f, qd_f)` -> `real_robot.Reading`), so `evaluation.run_reference` runs on it.

Metrics (same definitions and `_per_joint` code as `coarse_sim`, on the same trajectories):

* open loop: start from rest at the trajectory's first commanded point (the reset the robot did),
  replay the recorded commanded points q_cmd(1..n-1), compare the predicted link q, qd with the
  recorded readings at t = 1 .. n_reached - 1 (the neural model's open loop starts from the
  recorded reading p_o(0); both start at rest at the same point).
* one step: the motor side (rotor angle and velocity) is not measured, so the model keeps its own
  estimate: run the model along the recorded trajectory; before each 50 ms step t -> t+1 set the
  link q, qd to the recorded reading p_o(t) and the motor side to p_o(t) + the model's current SEA
  deflection (q_motor - q_link, qd_motor - qd_link) carried from its previous step (at t = 0: the
  reset's deflection), then simulate one step with the commanded point t+1 and compare with
  p_o(t+1). A one-step predictor in the sense of a state observer that corrects the measured part
  of the state and propagates the unmeasured part with the model.

Fit (`fit`): `scipy.optimize.least_squares` (TRF, forward-difference Jacobian, x_scale='jac',
bounds) on the open-loop residuals of whole training trajectories at every recorded point,
    r = [(q_pred - q_obs) / scale_q, (qd_pred - qd_obs) / scale_qd]
(a Gaussian likelihood with 1 mrad / 0.02 rad/s model-error scales), plus weak prior residuals
x / prior_sd (a tie-breaker for directions the data do not determine; with thousands of points it
moves a determined parameter by well under 1 %). Costs are logged per point: the sum over the 14
channels of (RMSE / scale)^2. Stages: (A) latency grid at the
nominal parameters on the training trajectories; (B) least squares at that latency, the validation
cost evaluated after every iteration, the best-validation iterate kept, stop after `patience`
iterations without validation improvement, or on the evaluation / time budget; (C) latency grid at
the fitted parameters on the validation trajectories; (D) if (C) picks another latency, a refit
from the stage-B parameters there; the final (parameters, latency) is the best on validation.

`FittedPhysics` (saved as JSON) carries the fitted `ArmParams` and latency; `mjx_env_kwargs` /
`make_mjx_env` turn it into the MJX pretraining env (`MJXEnv(params=..., latency_steps=...)`).

The simulator itself (`PhysicsSim`, `make_plan`, `hold_plan`) lives in `srcp_jax.robots.physics_sim`
with the other robots; this module fits it and re-exports those names.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from srcp_jax import controller as ctl
from srcp_jax import model as model_lib
from srcp_jax.configs import Config
from srcp_jax.robots.physics_sim import PhysicsSim, _Nominal, _clip_command, hold_plan, make_plan  # noqa: F401

FORMAT_VERSION = "srcp_jax.physics_fit/1"

PER_JOINT_GROUPS = ("sea_stiffness", "sea_damping", "motor_viscous", "motor_coulomb", "rotor_inertia")
DEFAULT_GROUPS = PER_JOINT_GROUPS + ("link_mass", "s1_spring_stiffness", "s1_spring_ref")
# (lo, hi) of the factor exp(x) (log groups) or of the shift in rad (s1_spring_ref)
GROUP_BOUNDS = {
    "sea_stiffness": (0.5, 2.0),
    "sea_damping": (0.1, 10.0),
    "motor_viscous": (0.1, 10.0),
    "motor_coulomb": (0.1, 10.0),
    "rotor_inertia": (0.5, 2.0),
    "link_mass": (0.7, 1.4),
    "s1_spring_stiffness": (0.5, 2.0),
    "s1_spring_ref": (-0.2, 0.2),
}
SHIFT_GROUPS = ("s1_spring_ref",)
_JOINT_TAGS = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
_LINK_TAGS = _JOINT_TAGS + ("hand",)


# ----------------------------------------------------------------------------------------------
# Parameterisation
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ParamSpace(Config):
    """x (size,) <-> ArmParams around `base` (module docstring)."""

    groups: tuple = DEFAULT_GROUPS
    per_link_mass: bool = False
    base: model_lib.ArmParams = model_lib.ArmParams()

    def __post_init__(self):
        object.__setattr__(self, "groups", tuple(self.groups))
        unknown = [g for g in self.groups if g not in GROUP_BOUNDS]
        if unknown:
            raise ValueError(f"unknown parameter groups {unknown}; choose from {list(GROUP_BOUNDS)}")
        if len(set(self.groups)) != len(self.groups):
            raise ValueError(f"duplicate parameter groups in {self.groups}")

    def group_size(self, g: str) -> int:
        if g in PER_JOINT_GROUPS:
            return 7
        if g == "link_mass":
            return 8 if self.per_link_mass else 1
        return 1

    @property
    def size(self) -> int:
        return sum(self.group_size(g) for g in self.groups)

    def slices(self) -> dict:
        out, i = {}, 0
        for g in self.groups:
            n = self.group_size(g)
            out[g] = slice(i, i + n)
            i += n
        return out

    def names(self) -> list[str]:
        out = []
        for g in self.groups:
            n = self.group_size(g)
            if n == 7:
                out += [f"{g}/{j}" for j in _JOINT_TAGS]
            elif n == 8:
                out += [f"{g}/{j}" for j in _LINK_TAGS]
            else:
                out.append(g)
        return out

    def identity(self) -> np.ndarray:
        return np.zeros(self.size)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.empty(self.size), np.empty(self.size)
        for g, s in self.slices().items():
            a, b = GROUP_BOUNDS[g]
            lo[s], hi[s] = (a, b) if g in SHIFT_GROUPS else (math.log(a), math.log(b))
        return lo, hi

    def to_arm_params(self, x) -> model_lib.ArmParams:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.size,):
            raise ValueError(f"parameter vector must have shape ({self.size},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"parameter vector has non-finite entries: {x}")
        b, kw = self.base, {}
        for g, s in self.slices().items():
            v = x[s]
            if g in PER_JOINT_GROUPS:
                kw[g] = tuple(np.asarray(getattr(b, g)) * np.exp(v))
            elif g == "link_mass":
                f = np.exp(v) if self.per_link_mass else np.full(8, math.exp(v[0]))
                kw["link_mass_scale"] = tuple(np.asarray(b.link_mass_scale) * f)
            elif g == "s1_spring_stiffness":
                kw["s1_spring_stiffness"] = float(b.s1_spring_stiffness * math.exp(v[0]))
            elif g == "s1_spring_ref":
                kw["s1_spring_ref"] = float(b.s1_spring_ref + v[0])
        return b.replace(**kw)

    def from_arm_params(self, p: model_lib.ArmParams) -> np.ndarray:
        """Inverse of to_arm_params (a shared link-mass scale is the mean of the 8 log factors)."""
        b, x = self.base, np.zeros(self.size)
        for g, s in self.slices().items():
            if g in PER_JOINT_GROUPS:
                x[s] = np.log(np.asarray(getattr(p, g)) / np.asarray(getattr(b, g)))
            elif g == "link_mass":
                lf = np.log(np.asarray(p.link_mass_scale) / np.asarray(b.link_mass_scale))
                x[s] = lf if self.per_link_mass else lf.mean()
            elif g == "s1_spring_stiffness":
                x[s] = math.log(p.s1_spring_stiffness / b.s1_spring_stiffness)
            elif g == "s1_spring_ref":
                x[s] = p.s1_spring_ref - b.s1_spring_ref
        return x

    def factors(self, x) -> dict:
        """{name: factor (or shift in rad for s1_spring_ref)} for reports."""
        x = np.asarray(x, dtype=float)
        out = {}
        for n, v, g in zip(self.names(), x, [g for g in self.groups for _ in range(self.group_size(g))]):
            out[n] = float(v) if g in SHIFT_GROUPS else float(math.exp(v))
        return out


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Episode:
    """One recorded trajectory: reset at q0, commanded points q_cmd/qd_cmd (n-1, 7) for t = 1..n-1,
    readings obs (n, 14) = [q_obs, qd_obs] at t = 0..n-1."""

    q0: np.ndarray
    q_cmd: np.ndarray
    qd_cmd: np.ndarray
    obs: np.ndarray
    key: str = ""

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])


def episodes_from_dataset(ds, indices) -> list[Episode]:
    """Episodes of trajectories `indices` of a dynamics_data set (rows up to n_reached; the reset
    point is the first commanded point, which is the reference start)."""
    e = ds.extras
    out = []
    for i in np.asarray(indices, dtype=int):
        n = int(e["n_reached"][i])
        if n < 2:
            continue
        obs = np.concatenate([e["q_obs"][i, :n], e["qd_obs"][i, :n]], -1).astype(np.float64)
        out.append(Episode(np.asarray(e["q_cmd"][i, 0], np.float64), np.asarray(e["q_cmd"][i, 1:n], np.float64),
                           np.asarray(e["qd_cmd"][i, 1:n], np.float64), obs, key=str(int(i))))
    return out


class Evaluator:
    """Simulates a fixed list of episodes for many (params, latency); caches the plans."""

    def __init__(self, episodes: Sequence[Episode], controller: ctl.ControllerConfig = ctl.ControllerConfig(),
                 base: model_lib.ArmParams = model_lib.ArmParams()):
        if not episodes:
            raise ValueError("Evaluator needs at least one episode")
        self.episodes, self.controller, self.base = list(episodes), controller, base
        self._plans: dict = {}
        self._holds = [hold_plan(ep.q0, controller, base) for ep in self.episodes]
        self.n_points = int(sum(ep.n - 1 for ep in self.episodes))
        self.n_sims = 0  # simulated trajectory sets (one per predict call)

    def plans(self, latency_steps: int) -> list[np.ndarray]:
        L = int(latency_steps)
        if L not in self._plans:
            self._plans[L] = [make_plan(ep.q0, ep.q_cmd, ep.qd_cmd, L, self.controller, self.base)
                              for ep in self.episodes]
        return self._plans[L]

    def predict(self, params: model_lib.ArmParams, latency_steps: int, one_step: bool = False) -> list[np.ndarray]:
        sim = PhysicsSim(params, latency_steps, self.controller)
        self.n_sims += 1
        return [sim.rollout(ep.q0, plan, hold, ep.obs[:-1] if one_step else None)
                for ep, plan, hold in zip(self.episodes, self.plans(latency_steps), self._holds)]

    def errors(self, params, latency_steps, one_step=False) -> np.ndarray:
        """(M, 14) prediction errors at t = 1..n-1 of every episode, concatenated."""
        preds = self.predict(params, latency_steps, one_step)
        return np.concatenate([p - ep.obs[1:] for p, ep in zip(preds, self.episodes)])

    def metrics(self, params, latency_steps) -> dict:
        """{'one_step_rmse', 'open_loop_rmse'} with coarse_sim's definitions and keys."""
        from srcp_jax.coarse_sim import _per_joint

        e1 = self.errors(params, latency_steps, one_step=True)
        one = _per_joint(np.nansum(e1 ** 2, 0), len(e1))
        one["n_transitions"] = int(len(e1))
        one["finite"] = bool(np.all(np.isfinite(e1)))
        preds = self.predict(params, latency_steps, one_step=False)
        err = [p - ep.obs[1:] for p, ep in zip(preds, self.episodes)]
        ea = np.concatenate(err)
        ol = _per_joint(np.nansum(ea ** 2, 0), len(ea))
        ol["max_abs_q_error_at_end_rad_mean"] = float(np.nanmean([np.abs(x[-1, :7]).max() for x in err]))
        ol["n_trajectories"], ol["n_points"] = len(err), int(len(ea))
        ol["finite"] = bool(np.all(np.isfinite(ea)))
        return {"one_step_rmse": one, "open_loop_rmse": ol}


# ----------------------------------------------------------------------------------------------
# Fit
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FitConfig(Config):
    groups: tuple = DEFAULT_GROUPS
    per_link_mass: bool = False
    latency_grid: tuple = tuple(range(0, 9))  # inner steps (ms)
    scale_q: float = 1e-3  # rad: residual scale of q (cost 1 = an RMSE of 1 mrad on one joint)
    scale_qd: float = 2e-2  # rad/s: residual scale of qd
    prior_sd_log: float = 1.5  # weak prior on the log factors
    prior_sd_shift: float = 0.3  # rad, on the S1 spring reference shift
    diff_step: float = 1e-3  # forward-difference step (absolute, in x, for |x| < 1)
    max_evals: int = 1000  # simulations of the training set (Jacobian columns included)
    patience: int = 4  # least-squares iterations without validation improvement
    time_limit_s: Optional[float] = None
    ftol: float = 1e-6
    xtol: float = 1e-6
    gtol: float = 1e-8
    refine_latency: bool = True

    def __post_init__(self):
        object.__setattr__(self, "groups", tuple(self.groups))
        object.__setattr__(self, "latency_grid", tuple(int(v) for v in self.latency_grid))
        if not self.latency_grid:
            raise ValueError("latency_grid must not be empty")
        if self.max_evals < 1 or self.patience < 1:
            raise ValueError("max_evals and patience must be >= 1")
        if min(self.scale_q, self.scale_qd, self.prior_sd_log, self.prior_sd_shift, self.diff_step) <= 0:
            raise ValueError("scales, prior SDs and diff_step must be positive")


@dataclasses.dataclass
class FittedPhysics:
    """A fitted (or nominal) physics simulator: ArmParams + command latency (inner 1 ms steps)."""

    arm_params: model_lib.ArmParams
    latency_steps: int
    x: Optional[np.ndarray] = None
    space: Optional[ParamSpace] = None
    info: dict = dataclasses.field(default_factory=dict)

    def simulator(self, controller: ctl.ControllerConfig = ctl.ControllerConfig()) -> PhysicsSim:
        return PhysicsSim(self.arm_params, self.latency_steps, controller)

    def to_dict(self) -> dict:
        d = {"format_version": FORMAT_VERSION, "arm_params": self.arm_params.to_dict(),
             "latency_steps": int(self.latency_steps), "info": self.info}
        if self.space is not None and self.x is not None:
            d.update(space=self.space.to_dict(), x=np.asarray(self.x).tolist(), x_names=self.space.names(),
                     factors=self.space.factors(self.x))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FittedPhysics":
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"physics fit format {d.get('format_version')!r}, this code reads {FORMAT_VERSION!r}")
        space = ParamSpace.from_dict(d["space"]) if "space" in d else None
        x = np.asarray(d["x"], float) if "x" in d else None
        return cls(model_lib.ArmParams.from_dict(d["arm_params"]), int(d["latency_steps"]), x, space, d.get("info", {}))


def save_fit(fitted: FittedPhysics, path, extra: Optional[dict] = None) -> Path:
    """Write `<path>/fit.json` atomically (path: a directory)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    doc = dict(fitted.to_dict(), **(extra or {}))
    tmp = path / "fit.json.tmp"
    from srcp_jax.provenance import _default

    tmp.write_text(json.dumps(doc, indent=2, default=_default) + "\n")
    os.replace(tmp, path / "fit.json")
    return path / "fit.json"


def load_fit(path) -> FittedPhysics:
    """From a directory written by save_fit (or the fit.json itself)."""
    path = Path(path)
    f = path / "fit.json" if path.is_dir() else path
    if not f.is_file():
        raise FileNotFoundError(f"physics fit not found: {f}")
    return FittedPhysics.from_dict(json.loads(f.read_text()))


def mjx_env_kwargs(fitted: FittedPhysics) -> dict:
    """Keyword arguments that make `envs.mjx_env.MJXEnv` simulate the fitted model (its
    nominal_phys() is then the fitted arm with the fitted latency; with randomization enabled the
    env still randomises around these parameters and draws its own latency)."""
    return {"params": fitted.arm_params, "latency_steps": int(fitted.latency_steps)}


def make_mjx_env(fitted: FittedPhysics, bank_q, bank_qd, bank_len, **kw):
    from srcp_jax.envs.mjx_env import MJXEnv

    return MJXEnv(bank_q, bank_qd, bank_len, **mjx_env_kwargs(fitted), **kw)


class _Stop(Exception):
    pass


def fit(train: Sequence[Episode], val: Sequence[Episode], config: FitConfig = FitConfig(),
        base: model_lib.ArmParams = model_lib.ArmParams(),
        controller: ctl.ControllerConfig = ctl.ControllerConfig(),
        log: Optional[Callable[[str], None]] = print, x0: Optional[np.ndarray] = None) -> FittedPhysics:
    """Fit the physical parameters (module docstring). Returns the best-validation FittedPhysics with
    info = {history, latency grids, evaluation counts, wall-clock, stop reasons}."""
    from scipy.optimize import least_squares

    cfg = config
    t_start = time.perf_counter()
    log = log or (lambda s: None)
    space = ParamSpace(cfg.groups, cfg.per_link_mass, base)
    ev_tr, ev_va = Evaluator(train, controller, base), Evaluator(val, controller, base)
    lo, hi = space.bounds()
    prior_sd = np.concatenate([np.full(space.group_size(g), cfg.prior_sd_shift if g in SHIFT_GROUPS else cfg.prior_sd_log)
                               for g in space.groups])
    scale = np.concatenate([np.full(7, cfg.scale_q), np.full(7, cfg.scale_qd)])
    counts = {"train_sims": 0, "val_sims": 0}

    def data_res(ev, x, L):
        e = ev.errors(space.to_arm_params(x), L) / scale
        return np.where(np.isfinite(e), e, 1e3).ravel()

    def cost_of(ev, x, L, key):
        """data cost per point: sum over the 14 channels of (RMSE / scale)^2"""
        counts[key] += 1
        r = data_res(ev, x, L)
        return float(r @ r) / ev.n_points

    def elapsed():
        return time.perf_counter() - t_start

    history = []
    best = {"val": math.inf, "x": None, "L": None}

    def note_val(x, L, stage, it, train_cost=None):
        v = cost_of(ev_va, x, L, "val_sims")
        history.append({"stage": stage, "iteration": it, "latency_steps": int(L), "train_cost": train_cost,
                        "val_cost": v, "train_sims": counts["train_sims"], "wall_s": elapsed()})
        if v < best["val"]:
            best.update(val=v, x=np.array(x, float), L=int(L))
        return v

    def lsq(x_init, L, stage, budget):
        """least squares at latency L from x_init, validation after every iteration."""
        state = {"it": 0, "since_best": 0, "best_val": math.inf, "reason": "converged"}
        start_sims = counts["train_sims"]

        def fun(x):
            if counts["train_sims"] - start_sims >= budget:
                raise _Stop("max_evals")
            counts["train_sims"] += 1
            r = data_res(ev_tr, x, L)
            return np.concatenate([r, x / prior_sd])

        v0 = note_val(x_init, L, stage, 0)
        state["best_val"] = v0

        def callback(intermediate_result):
            state["it"] += 1
            x = intermediate_result.x
            tc = 2.0 * float(intermediate_result.cost) / ev_tr.n_points  # objective per point (prior incl.)
            v = note_val(x, L, stage, state["it"], tc)
            log(f"  [{stage}] it {state['it']:3d} latency {L} ms: train cost {tc:.4f}  val cost {v:.4f}  "
                f"({counts['train_sims']} train sims, {elapsed():.0f} s)")
            if v < state["best_val"] * (1 - 1e-4):
                state["best_val"], state["since_best"] = v, 0
            else:
                state["since_best"] += 1
            if state["since_best"] >= cfg.patience:
                state["reason"] = f"validation patience ({cfg.patience} iterations)"
                raise StopIteration
            if cfg.time_limit_s is not None and elapsed() > cfg.time_limit_s:
                state["reason"] = "time limit"
                raise StopIteration

        try:
            res = least_squares(fun, np.clip(x_init, lo, hi), bounds=(lo, hi), method="trf", x_scale="jac",
                                diff_step=cfg.diff_step, ftol=cfg.ftol, xtol=cfg.xtol, gtol=cfg.gtol,
                                callback=callback, max_nfev=10 ** 6)
            if res.status != -2:
                state["reason"] = f"scipy: {res.message}"
        except _Stop:
            state["reason"] = "max_evals"
        return state

    x_init = space.identity() if x0 is None else np.asarray(x0, float)
    # (A) latency at the starting parameters, on the training set
    grid_a = {}
    for L in cfg.latency_grid:
        grid_a[L] = cost_of(ev_tr, x_init, L, "train_sims")
    L_a = min(grid_a, key=grid_a.get)
    log("  [A] latency grid at start (train cost): " + ", ".join(f"{k}:{v:.3f}" for k, v in grid_a.items())
        + f" -> {L_a} ms")
    # (B) continuous parameters at L_a
    budget = cfg.max_evals - counts["train_sims"]
    st_b = lsq(x_init, L_a, "B", budget)
    stages = {"B": {"latency_steps": L_a, "stopped": st_b["reason"], "iterations": st_b["it"]}}
    x_b, L_b = best["x"].copy(), best["L"]
    # (C) latency at the stage-B parameters, on the validation set
    grid_c = {}
    if len(cfg.latency_grid) > 1:
        for L in cfg.latency_grid:
            grid_c[L] = cost_of(ev_va, x_b, L, "val_sims")
            if grid_c[L] < best["val"]:
                best.update(val=grid_c[L], x=x_b.copy(), L=int(L))
        log("  [C] latency grid at fitted params (val cost): " + ", ".join(f"{k}:{v:.3f}" for k, v in grid_c.items())
            + f" -> {best['L']} ms")
    # (D) refit at the new latency if it changed
    if cfg.refine_latency and best["L"] != L_b:
        budget = cfg.max_evals - counts["train_sims"]
        if budget > space.size + 1 and (cfg.time_limit_s is None or elapsed() < cfg.time_limit_s):
            st_d = lsq(best["x"], best["L"], "D", budget)
            stages["D"] = {"latency_steps": best["L"], "stopped": st_d["reason"], "iterations": st_d["it"]}
        else:
            stages["D"] = {"skipped": "budget exhausted"}
    wall = elapsed()
    info = {"fit_wallclock_s": wall, "train_sims": counts["train_sims"], "val_sims": counts["val_sims"],
            "best_val_cost": best["val"], "latency_grid_train_at_start": {str(k): v for k, v in grid_a.items()},
            "latency_grid_val_at_stage_b": {str(k): v for k, v in grid_c.items()}, "stages": stages,
            "history": history, "config": cfg.to_dict(), "n_train_episodes": len(train), "n_val_episodes": len(val),
            "train_keys": [ep.key for ep in train], "val_keys": [ep.key for ep in val],
            "n_train_points": ev_tr.n_points, "n_val_points": ev_va.n_points}
    log(f"  fit done: latency {best['L']} ms, best val cost {best['val']:.4f}, {counts['train_sims']} train sims, "
        f"{wall:.0f} s")
    return FittedPhysics(space.to_arm_params(best["x"]), best["L"], best["x"], space, info)


def nominal(base: model_lib.ArmParams = model_lib.ArmParams(), latency_steps: int = 0,
            groups: tuple = DEFAULT_GROUPS) -> FittedPhysics:
    """The unfitted nominal model (x = 0) as a FittedPhysics."""
    space = ParamSpace(groups, False, base)
    return FittedPhysics(base, int(latency_steps), space.identity(), space, {"fit_wallclock_s": 0.0})
