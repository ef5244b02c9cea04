"""Random reference trajectories for Baxter's left arm (paper, section "Experiments").

One file on purpose: the generator, its feasibility checks and the cached standard sets
share one config and version.

The paper: "We cover the region Y in front and to the side of the robot with approximate dimensions
of 1.4 x 0.7 x 1.0 m. Each trajectory is defined by a start and a goal plus 1-3 intermediate points.
Each point represents a 6D end-effector pose and is drawn randomly from Y. An inverse kinematics
solver is used to convert trajectories to joint space. A trajectory is checked for joint, velocity
and acceleration limits, as well as for collisions before execution. If found to be unfeasible, a
new trajectory is generated."  Policy steps are dt = 0.05 s (20 Hz); the caption of the training
figure (fig:reward) gives "Average iterations per trajectory: 118", i.e. about 5.9 s.

Pipeline (numpy for sampling and bookkeeping, one jitted + vmapped JAX IK for the heavy part):

1. Poses. Tool-point positions uniform in the box `TrajectoryConfig.region_lo/hi` (base frame);
   orientations from `sample_orientations` (tool axis in a cone, bounded roll).
2. IK, waypoint by waypoint, batched over trajectories, pose attempts and seeds
   (`kinematics.ik`, Levenberg-Marquardt). Seeds: the previous waypoint's solution (continuity),
   a perturbed copy of it, the neutral pose, random configurations. Among the converged seeds the one
   with the shortest segment to the previous waypoint is kept (the start waypoint: closest to the
   neutral pose). A pose that no seed reaches within (ik_pos_tol, ik_rot_tol), or whose every
   converged solution is in collision, is resampled (resampling one waypoint instead of the whole
   trajectory wastes less IK; the remaining, segment-interior collisions reject the trajectory).
3. Time parametrisation (`time_parametrize`): each segment is a synchronised minimum-jerk
   (quintic) rest-to-rest profile, so the arm stops at every waypoint; the paper's example
   trajectory (fig:trajectories: accelerating 0-1 s and 2.5-3.5 s, decelerating 1-2 s and
   3.5-4.5 s) shows the same pattern. The
   segment duration is the smallest that keeps the peak |qd| <= f q̇_lim and |qdd| <= f q̈_lim for
   every joint (peak velocity 1.875 dq/T, peak acceleration 5.7735 dq/T^2), f = speed_fraction,
   at least min_segment_duration, rounded up to whole dt so waypoints fall on samples.
4. Feasibility on the sampled arrays: joint, velocity and acceleration limits (with a tolerance),
   collision at every sample through `collision_fn`; a trajectory that fails is dropped and a new
   one is generated. Everything random comes from one `numpy.random.Generator(seed)` and the batch
   shapes are fixed by the config, so a seed gives identical arrays (same jax_enable_x64 mode; the
   IK runs in float32 either way), and the first k trajectories of a set of n > k are the set of k.

Region and orientation (defaults of `TrajectoryConfig`, justified by reachability):
    x in [0.20, 0.90] (0.70 m), y in [-0.30, 1.10] (1.40 m), z in [-0.35, 0.65] (1.00 m), base
    frame, for the electric-gripper tip (tool_offset = baxter_facts.GRIPPER_TOOL_OFFSET). This is
    the paper's 1.4 x 0.7 x 1.0 m "in front and to the side of the robot": y spans from in front of
    the torso's right half to beside the arm (at q = 0 the arm points 45 deg outward, hand at
    y = 0.99), x starts 0.11 m in front of the torso box of `srcp_jax.model` (x <= 0.09), and z runs
    from 5 cm above that model's table (TABLE_TOP_Z = -0.40) to 0.25 m above the shoulder (S1 at
    z = 0.40). The box was placed to balance reachability: with the orientation distribution below,
    53 % of its poses have a collision-free IK solution (4,096 samples, 8 seeds each); every 0.2 m
    slab of it is at least 21 % reachable (x 0.80-0.90: 24 %, y 0.90-1.10: 21 %, z 0.45-0.65:
    29 %, the rest 38-71 %); shifting the box by +0.05 m in x and +0.1 m in y would leave slabs at
    9 %. Unreachable (or colliding) poses are resampled, so Y is the box intersected with the
    reachable set.
    Orientation: the hand's +z (tool) axis uniform on the spherical cap of half-angle 45 deg about
    straight down (tabletop-style poses, as in the neutral and untucked poses); roll about the tool
    axis uniform within +-45 deg of the reference hand frame (the neutral pose's hand frame, carried
    to straight down by the minimal rotation). In a first, similar box the orientation spread
    hardly changed durations (cone/roll 30/30 to 45/45 deg: 6.06 to 6.27 s mean at full speed),
    and a cap about an outward-tilted axis (0.5, 0.5, -0.71) gave 2x more waypoint IK solutions in
    collision with the torso and 0.7 s longer trajectories.

Speed: speed_fraction = 1.0, i.e. the full URDF velocity limits and MoveIt's 2 rad/s^2. Even so
the mean duration is 6.24 s (124.9 policy steps, std 1.96 s, range 2.35-13.5 s; the 1000-trajectory
'train' set; the 100-trajectory 'test' set: 6.25 s) against the paper's 118 steps: a fraction below
1 only lengthens them (0.9: about 6.6 s, durations scale as 1/sqrt(fraction)).
The joint motions between random poses 1.4 m apart are large (the limiting joint moves ~1.9 rad
per segment) and the quintic needs T = sqrt(5.77 dq / qdd_lim) for them.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import kinematics as kin
from srcp_jax import provenance
from srcp_jax.cli import one_line
from srcp_jax.configs import Config

FORMAT_VERSION = "srcp_jax.trajectories/1"  # layout of the saved file
GENERATOR_VERSION = "srcp-traj-1"  # bump when the sampling/IK/time parametrisation changes

# Named sets. The test set is never used for training or tuning.
TEST_SET_SEED = 20220523
TEST_SET_SIZE = 100
VALIDATION_SEED = 20220524
VALIDATION_SET_SIZE = 100
TRAIN_SEED_BASE = 1_000_000  # training run r uses TRAIN_SEED_BASE + r
TRAIN_SET_SIZE = 1000  # one paper training run: 1000 random trajectories
assert not (TRAIN_SEED_BASE <= TEST_SET_SEED < TRAIN_SEED_BASE + 10_000_000)

# Peaks of the quintic minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (tau in [0, 1]).
QUINTIC_PEAK_VEL = 1.875  # max ds/dtau at tau = 1/2
QUINTIC_PEAK_ACC = 10.0 / math.sqrt(3.0)  # 5.7735, max |d2s/dtau2| at tau = 1/2 -+ sqrt(3)/6

CollisionFn = Callable[[np.ndarray], np.ndarray]
PathLike = Union[str, os.PathLike]


class TrajectoryFileError(ValueError):
    """A saved trajectory set is missing, unreadable or fails validation."""


# --------------------------------------------------------------------------- config


def joint_vector(values: Union[Mapping[str, float], Sequence[float], float], default: float = 0.0) -> np.ndarray:
    """Per-joint values as a (7,) array from a scalar, a length-7 sequence (s0..w2) or a mapping
    {joint name: value} (names as in `baxter_facts.joint_index`: 'left_s1' or 's1'); joints not in
    the mapping get `default`. Unknown names raise KeyError naming them."""
    if isinstance(values, Mapping):
        out = np.full(bf.NUM_JOINTS, float(default))
        for name, v in values.items():
            out[bf.joint_index(name)] = float(v)
        return out
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0:
        return np.full(bf.NUM_JOINTS, float(arr))
    if arr.shape != (bf.NUM_JOINTS,):
        raise ValueError(
            f"per-joint values need shape ({bf.NUM_JOINTS},) or a {{joint name: value}} mapping, got shape {arr.shape}"
        )
    return arr


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig(Config):
    """How random reference trajectories are drawn. Saved with every set (`metadata['config']`).

    Region and orientation: see the module docstring for the reasoning behind the defaults.
    """

    # Region Y of the tool point in the base frame (m): the paper's 1.4 x 0.7 x 1.0 m box.
    region_lo: tuple[float, float, float] = (0.20, -0.30, -0.35)
    region_hi: tuple[float, float, float] = (0.90, 1.10, 0.65)
    # Tool point along the hand's +z (m); the electric-gripper tip by default.
    tool_offset: float = bf.GRIPPER_TOOL_OFFSET
    # Orientation: hand +z uniform on a cap of half-angle `orientation_cone` (rad) about the nominal
    # direction, roll about the tool axis uniform in [-roll_range, roll_range] (rad).
    orientation_nominal: tuple[float, float, float] = (0.0, 0.0, -1.0)
    orientation_cone: float = math.radians(45.0)
    roll_range: float = math.radians(45.0)
    # Start + goal + n_intermediate points, n_intermediate uniform in [min, max] (paper: 1-3).
    n_intermediate_min: int = 1
    n_intermediate_max: int = 3
    dt: float = 0.05  # policy period (20 Hz), sample spacing
    # Fraction of the velocity and acceleration limits the time parametrisation may use. The paper
    # averages 118 steps x 0.05 s = 5.9 s; even the full limits give 6.1-6.3 s (module docstring).
    speed_fraction: float = 1.0
    # Per-joint overrides of speed_fraction, ((joint name, fraction), ...); a dict is accepted.
    joint_speed_fraction: tuple[tuple[str, float], ...] = ()
    min_segment_duration: float = 0.5  # s, floor for a segment between (nearly) equal waypoints
    # IK.
    ik_pos_tol: float = 0.01  # m
    ik_rot_tol: float = 0.05  # rad
    ik_iters: int = 50
    ik_rot_weight: float = 0.5  # m per rad in the IK cost
    joint_limit_margin: float = 0.02  # rad, IK solutions stay this far inside the position limits
    ik_random_seeds: int = 2  # random-configuration seeds per pose, besides prev / perturbed / neutral
    ik_seed_noise: float = 0.3  # rad, std of the perturbed-previous seed
    ik_slots: int = 256  # pose attempts per batched IK call (fixed shape: one compile)
    ik_max_rounds: int = 12  # resampling rounds per waypoint before the trajectory is dropped
    batch_size: int = 128  # trajectories drawn per batch
    # Feasibility.
    collision_margin: float = 0.0  # m, passed to model.make_collision_checker(margin=...)
    limit_tol: float = 1e-6  # relative tolerance of the velocity/acceleration check
    max_attempts_factor: int = 50  # give up after n * factor candidate trajectories
    version: str = GENERATOR_VERSION

    def __post_init__(self):
        if isinstance(self.joint_speed_fraction, Mapping):
            object.__setattr__(self, "joint_speed_fraction", tuple(sorted(self.joint_speed_fraction.items())))
        pairs = tuple((str(n), float(v)) for n, v in self.joint_speed_fraction)
        for name, _ in pairs:
            bf.joint_index(name)  # KeyError naming the unknown joint
        object.__setattr__(self, "joint_speed_fraction", pairs)
        for f in ("region_lo", "region_hi", "orientation_nominal"):
            object.__setattr__(self, f, tuple(float(v) for v in getattr(self, f)))
        if not all(lo < hi for lo, hi in zip(self.region_lo, self.region_hi)):
            raise ValueError(f"region_lo {self.region_lo} must be below region_hi {self.region_hi} on every axis")
        if not 1 <= self.n_intermediate_min <= self.n_intermediate_max:
            raise ValueError("need 1 <= n_intermediate_min <= n_intermediate_max")
        if not 0.0 < self.speed_fraction <= 1.0:
            raise ValueError(f"speed_fraction must be in (0, 1], got {self.speed_fraction}")
        if self.dt <= 0:
            raise ValueError(f"dt must be positive, got {self.dt}")

    @property
    def max_waypoints(self) -> int:
        return self.n_intermediate_max + 2

    def speed_fractions(self) -> np.ndarray:
        """(7,) fraction of the limits used per joint."""
        return joint_vector(dict(self.joint_speed_fraction), default=self.speed_fraction)

    def velocity_limits(self) -> np.ndarray:
        return self.speed_fractions() * bf.QD_LIMIT

    def acceleration_limits(self) -> np.ndarray:
        return self.speed_fractions() * bf.QDD_LIMIT


# --------------------------------------------------------------------------- sampling


def _rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about unit axes (..., 3) by angles (...)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


@functools.lru_cache(maxsize=8)
def _reference_rotation(nominal: tuple[float, float, float]) -> np.ndarray:
    """Neutral-pose hand frame, turned by the minimal rotation that takes its +z to `nominal`."""
    r_neutral = np.asarray(kin.hand_pose(jnp.asarray(bf.NEUTRAL_Q))[1], dtype=float)
    r_neutral = _orthonormalise(r_neutral)
    n = np.asarray(nominal, dtype=float)
    n = n / np.linalg.norm(n)
    z0 = r_neutral[:, 2]
    axis = np.cross(z0, n)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return r_neutral
    angle = math.atan2(s, float(z0 @ n))
    return _rodrigues(axis / s, np.asarray(angle)) @ r_neutral


def _orthonormalise(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def sample_positions(rng: np.random.Generator, n: int, cfg: TrajectoryConfig) -> np.ndarray:
    """(n, 3) tool-point positions uniform in the region box."""
    return rng.uniform(np.asarray(cfg.region_lo), np.asarray(cfg.region_hi), size=(n, 3))


def sample_orientations(rng: np.random.Generator, n: int, cfg: TrajectoryConfig) -> np.ndarray:
    """(n, 3, 3) hand rotations: +z uniform on the cap of half-angle `orientation_cone` about
    `orientation_nominal`, roll about +z uniform in [-roll_range, roll_range] from the reference frame."""
    r_ref = _reference_rotation(cfg.orientation_nominal)
    cos_tilt = rng.uniform(math.cos(cfg.orientation_cone), 1.0, size=n)
    tilt = np.arccos(np.clip(cos_tilt, -1.0, 1.0))
    azimuth = rng.uniform(-math.pi, math.pi, size=n)
    roll = rng.uniform(-cfg.roll_range, cfg.roll_range, size=n)
    tilt_axis = np.cos(azimuth)[:, None] * r_ref[:, 0] + np.sin(azimuth)[:, None] * r_ref[:, 1]
    r_roll = _rodrigues(np.tile([0.0, 0.0, 1.0], (n, 1)), roll)
    return _rodrigues(tilt_axis, tilt) @ r_ref @ r_roll


# --------------------------------------------------------------------------- time parametrisation


def segment_steps(
    q0: np.ndarray, q1: np.ndarray, vel_limit: np.ndarray, acc_limit: np.ndarray, dt: float, min_duration: float = 0.0
) -> np.ndarray:
    """Whole-dt steps of the shortest synchronised quintic segment(s) q0 -> q1 within the limits.

    Broadcasts over leading axes of q0/q1 (..., 7) -> (...) int.
    """
    dq = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    t_vel = QUINTIC_PEAK_VEL * dq / vel_limit
    t_acc = np.sqrt(QUINTIC_PEAK_ACC * dq / acc_limit)
    duration = np.maximum(np.max(np.maximum(t_vel, t_acc), axis=-1), min_duration)
    # Round up to whole dt; the small slack keeps exact multiples from gaining a step.
    return np.maximum(np.ceil(duration / dt - 1e-9), 1).astype(np.int64)


def time_parametrize(
    waypoints: np.ndarray,
    dt: float,
    vel_limit: np.ndarray,
    acc_limit: np.ndarray,
    min_segment_duration: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rest-to-rest quintic segments through joint-space waypoints (K, 7), sampled every dt.

    Returns q, qd, qdd of shape (T, 7) and the sample index of every waypoint (K,). The first and
    last samples are at rest (qd = qdd = 0), waypoints are hit exactly at their sample, and
    max |qd| <= vel_limit, max |qdd| <= acc_limit per joint (analytic peaks of the profile).
    """
    waypoints = np.asarray(waypoints, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[1] != bf.NUM_JOINTS or waypoints.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (K >= 2, {bf.NUM_JOINTS}), got {waypoints.shape}")
    steps = segment_steps(waypoints[:-1], waypoints[1:], vel_limit, acc_limit, dt, min_segment_duration)
    qs, qds, qdds = [], [], []
    for k, n in enumerate(steps):
        duration = n * dt
        tau = np.arange(n, dtype=float)[:, None] / n
        s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
        delta = waypoints[k + 1] - waypoints[k]
        qs.append(waypoints[k] + s * delta)
        qds.append(ds * delta / duration)
        qdds.append(dds * delta / duration**2)
    qs.append(waypoints[-1:])
    qds.append(np.zeros((1, bf.NUM_JOINTS)))
    qdds.append(np.zeros((1, bf.NUM_JOINTS)))
    wp_steps = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    return np.concatenate(qs), np.concatenate(qds), np.concatenate(qdds), wp_steps


# --------------------------------------------------------------------------- validation


def _where(name: str, n: Optional[int], t: int, j: int, dt: Optional[float]) -> str:
    traj = f"trajectory {n}, " if n is not None else ""
    time_s = f" ({t * dt:.3f} s)" if dt else ""
    return f"{name}: {traj}time index {t}{time_s}, joint {bf.JOINT_NAMES[j]} (index {j})"


def validate_trajectory(
    q: np.ndarray,
    qd: np.ndarray,
    lengths: Optional[np.ndarray] = None,
    qdd: Optional[np.ndarray] = None,
    *,
    dt: Optional[float] = None,
    vel_limit: Optional[Union[Mapping[str, float], Sequence[float]]] = None,
    acc_limit: Optional[Union[Mapping[str, float], Sequence[float]]] = None,
    q_tol: float = 1e-9,
    rel_tol: float = 1e-6,
    rest_tol: Optional[float] = None,
) -> None:
    """Raise ValueError naming the trajectory, time index and joint of the first problem.

    q, qd (and qdd) are (T, 7) or padded (N, T, 7) with `lengths` (N,): only t < length is
    checked. Checks: shapes, finiteness, position limits (+ q_tol), |qd| <= vel_limit and
    |qdd| <= acc_limit (relative tolerance rel_tol; defaults: the arm's QD_LIMIT / QDD_LIMIT; a
    {joint name: limit} mapping is accepted), and with rest_tol the first and last valid samples at rest.
    """
    q = np.asarray(q)
    single = q.ndim == 2
    if q.ndim not in (2, 3) or q.shape[-1] != bf.NUM_JOINTS:
        raise ValueError(f"q must have shape (T, {bf.NUM_JOINTS}) or (N, T, {bf.NUM_JOINTS}), got {q.shape}")
    arrays = {"q": q, "qd": np.asarray(qd)}
    if qdd is not None:
        arrays["qdd"] = np.asarray(qdd)
    for name, a in arrays.items():
        if a.shape != q.shape:
            raise ValueError(f"{name} has shape {a.shape}, expected {q.shape} (same as q)")
    if single:
        arrays = {k: v[None] for k, v in arrays.items()}
    n, t_max = arrays["q"].shape[:2]
    if t_max < 1:
        raise ValueError("trajectory has no samples (T = 0)")
    if lengths is None:
        lengths = np.full(n, t_max, dtype=np.int64)
    else:
        lengths = np.atleast_1d(np.asarray(lengths))
        if lengths.shape != (n,):
            raise ValueError(f"lengths has shape {lengths.shape}, expected ({n},)")
        if not np.issubdtype(lengths.dtype, np.integer):
            raise ValueError(f"lengths must be integers, got dtype {lengths.dtype}")
        bad = np.flatnonzero((lengths < 1) | (lengths > t_max))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"lengths[{i}] = {int(lengths[i])} is outside [1, {t_max}] (T_max)")
    valid = np.arange(t_max)[None, :] < lengths[:, None]  # (N, T)

    def first(mask3):  # (N, T, 7) bool -> (n, t, j) of the first True in valid samples
        hit = np.argwhere(mask3 & valid[..., None])
        return tuple(int(v) for v in hit[0]) if hit.size else None

    for name, a in arrays.items():
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"{name} must be a float array, got dtype {a.dtype}")
        loc = first(~np.isfinite(a))
        if loc:
            i, t, j = loc
            raise ValueError(f"non-finite value ({a[i, t, j]}) in {_where(name, None if single else i, t, j, dt)}")
    qa = arrays["q"]
    lo, hi = bf.Q_LOWER - q_tol, bf.Q_UPPER + q_tol
    for mask, word in (((qa < lo), "below lower"), ((qa > hi), "above upper")):
        loc = first(mask)
        if loc:
            i, t, j = loc
            lim = bf.Q_LOWER[j] if word.startswith("below") else bf.Q_UPPER[j]
            raise ValueError(
                f"joint position outside limits in {_where('q', None if single else i, t, j, dt)}: "
                f"{qa[i, t, j]:.6f} rad is {word} limit {lim:.6f} rad"
            )
    limits = {
        "qd": bf.QD_LIMIT if vel_limit is None else joint_vector(vel_limit, default=np.inf),
        "qdd": bf.QDD_LIMIT if acc_limit is None else joint_vector(acc_limit, default=np.inf),
    }
    units = {"qd": "rad/s", "qdd": "rad/s^2"}
    for name in ("qd", "qdd"):
        if name not in arrays:
            continue
        a, lim = arrays[name], limits[name]
        loc = first(np.abs(a) > lim * (1.0 + rel_tol) + 1e-12)
        if loc:
            i, t, j = loc
            kind = "velocity" if name == "qd" else "acceleration"
            raise ValueError(
                f"joint {kind} limit exceeded in {_where(name, None if single else i, t, j, dt)}: "
                f"|{a[i, t, j]:.6f}| > {lim[j]:.6f} {units[name]}"
            )
    if rest_tol is not None:
        for name in [k for k in ("qd", "qdd") if k in arrays]:
            a = arrays[name]
            for i in range(n):
                for t in (0, int(lengths[i]) - 1):
                    j = int(np.argmax(np.abs(a[i, t])))
                    if abs(a[i, t, j]) > rest_tol:
                        raise ValueError(
                            f"not at rest: {_where(name, None if single else i, t, j, dt)} has {a[i, t, j]:.3g} (tol {rest_tol})"
                        )


# --------------------------------------------------------------------------- the set


_ARRAY_FIELDS = (
    "q", "qd", "qdd", "lengths", "mask", "n_waypoints", "waypoints_q", "waypoint_steps", "waypoint_pos", "waypoint_rot",
)


@dataclasses.dataclass
class TrajectorySet:
    """N padded reference trajectories sampled every dt.

    q, qd, qdd: (N, T_max, 7); samples t >= lengths[i] hold the final pose at rest (qd = qdd = 0),
    mask[i, t] = t < lengths[i]. Waypoints (K_max = cfg.max_waypoints), padded by repeating the last:
    waypoints_q (N, K, 7) joint solutions, waypoint_steps (N, K) sample indices, waypoint_pos (N, K, 3)
    and waypoint_rot (N, K, 3, 3) the sampled target tool poses, n_waypoints (N,) the count.
    extras: arrays with leading dimension N (e.g. per-trajectory baseline statistics); they round
    trip through save/load. metadata: JSON-serialisable dict (seed, region, config, limits, version,
    generator info, anything else a caller adds).
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    lengths: np.ndarray
    mask: np.ndarray
    n_waypoints: np.ndarray
    waypoints_q: np.ndarray
    waypoint_steps: np.ndarray
    waypoint_pos: np.ndarray
    waypoint_rot: np.ndarray
    metadata: dict = dataclasses.field(default_factory=dict)
    extras: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def dt(self) -> float:
        return float(self.metadata.get("config", {}).get("dt", TrajectoryConfig.dt))

    @property
    def t_max(self) -> int:
        return int(self.q.shape[1])

    @property
    def durations(self) -> np.ndarray:
        """(N,) seconds from the first to the last sample."""
        return (self.lengths - 1) * self.dt

    def joint(self, name: str, which: str = "q") -> np.ndarray:
        """(N, T_max) series of one joint ('left_e1' or 'e1'); which in {'q', 'qd', 'qdd'}."""
        if which not in ("q", "qd", "qdd"):
            raise ValueError(f"which must be 'q', 'qd' or 'qdd', got {which!r}")
        return getattr(self, which)[..., bf.joint_index(name)]

    def trajectory(self, i: int) -> dict:
        """Unpadded arrays of trajectory i: q, qd, qdd (T, 7), waypoints_q (K, 7), waypoint_steps (K,), ..."""
        n, k = int(self.lengths[i]), int(self.n_waypoints[i])
        out = {"q": self.q[i, :n], "qd": self.qd[i, :n], "qdd": self.qdd[i, :n]}
        for f in ("waypoints_q", "waypoint_steps", "waypoint_pos", "waypoint_rot"):
            out[f] = getattr(self, f)[i, :k]
        out.update({f"extra/{key}": v[i] for key, v in self.extras.items()})
        return out

    def subset(self, indices) -> "TrajectorySet":
        idx = np.asarray(indices)
        arrays = {f: getattr(self, f)[idx] for f in _ARRAY_FIELDS}
        t_max = int(arrays["lengths"].max()) if arrays["lengths"].size else 0
        for f in ("q", "qd", "qdd", "mask"):
            arrays[f] = arrays[f][:, :t_max]
        meta = json.loads(json.dumps(self.metadata))
        meta["n"] = int(idx.size)
        meta["subset_of"] = {"n": len(self), "indices": idx.tolist()}
        return TrajectorySet(**arrays, metadata=meta, extras={k: v[idx] for k, v in self.extras.items()})

    def validate(self, *, what: str = "trajectory set") -> None:
        """Shapes, dtypes, NaNs, limits, mask/lengths consistency; raises ValueError naming the problem."""
        n = self.q.shape[0] if self.q.ndim == 3 else None
        if self.q.ndim != 3 or self.q.shape[2] != bf.NUM_JOINTS:
            raise ValueError(f"{what}: q must have shape (N, T_max, {bf.NUM_JOINTS}), got {self.q.shape}")
        t_max = self.q.shape[1]
        k_max = self.waypoints_q.shape[1] if self.waypoints_q.ndim == 3 else None
        expected = {
            "qd": (n, t_max, 7),
            "qdd": (n, t_max, 7),
            "lengths": (n,),
            "mask": (n, t_max),
            "n_waypoints": (n,),
            "waypoints_q": (n, k_max, 7),
            "waypoint_steps": (n, k_max),
            "waypoint_pos": (n, k_max, 3),
            "waypoint_rot": (n, k_max, 3, 3),
        }
        for f, shape in expected.items():
            a = getattr(self, f)
            if a.shape != shape or None in shape:
                raise ValueError(f"{what}: array {f!r} has shape {a.shape}, expected {shape}")
        for key, v in self.extras.items():
            if np.asarray(v).ndim < 1 or np.asarray(v).shape[0] != n:
                raise ValueError(f"{what}: extra array {key!r} has shape {np.shape(v)}, expected leading dimension N = {n}")
        try:
            validate_trajectory(self.q, self.qd, self.lengths, self.qdd, dt=self.dt)
        except ValueError as e:
            raise ValueError(f"{what}: {e}") from None
        if not np.array_equal(self.mask, np.arange(t_max)[None, :] < self.lengths[:, None]):
            raise ValueError(f"{what}: mask does not match lengths")
        for f in ("q", "qd", "qdd", "waypoints_q", "waypoint_pos", "waypoint_rot"):  # incl. padding
            if not np.all(np.isfinite(getattr(self, f))):
                raise ValueError(f"{what}: non-finite values in {f!r}")
        if np.any((self.n_waypoints < 2) | (self.n_waypoints > k_max)):
            raise ValueError(f"{what}: n_waypoints outside [2, {k_max}]")

    # ---- persistence

    def save(self, path: PathLike) -> Path:
        """Write `path` (.npz, arrays + embedded metadata JSON) and `path` with suffix .json (a
        human-readable copy of the metadata; `load` reads only the embedded one)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.metadata)
        meta["format_version"] = FORMAT_VERSION
        meta["extras_keys"] = sorted(self.extras)
        meta_json = json.dumps(meta, sort_keys=True)
        arrays = {f: np.asarray(getattr(self, f)) for f in _ARRAY_FIELDS}
        for key, v in self.extras.items():
            if "/" in key or not key:
                raise ValueError(f"extras key {key!r} must be a non-empty name without '/'")
            arrays[f"extra__{key}"] = np.asarray(v)
        provenance.write_npz(path, compressed=True, metadata_json=np.array(meta_json), **arrays)
        json_path = path.with_suffix(".json")
        tmp = provenance.temp_path(json_path)
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, json_path)
        return path

    @classmethod
    def load(cls, path: PathLike, *, expected_version: Optional[str] = None) -> "TrajectorySet":
        return load(path, expected_version=expected_version)


def load(path: PathLike, *, expected_version: Optional[str] = None) -> TrajectorySet:
    """Read a set written by `TrajectorySet.save` and validate it.

    Raises FileNotFoundError for a missing file and TrajectoryFileError (a ValueError) naming the
    problem for a corrupt/truncated file, missing arrays, wrong shapes, NaNs, values outside the
    joint/velocity/acceleration limits, a file-format version mismatch, or (if `expected_version`
    is given) a generator-version mismatch.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory set file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}  # reads (and CRC-checks) every member
    except Exception as e:  # BadZipFile, EOFError, OSError, ValueError, zlib.error, ...
        raise TrajectoryFileError(f"{path}: not a readable .npz (corrupt or truncated): {type(e).__name__}: {e}") from e
    if "metadata_json" not in data:
        raise TrajectoryFileError(f"{path}: missing array 'metadata_json' (not a trajectory set file?)")
    try:
        meta = json.loads(str(data.pop("metadata_json")))
    except json.JSONDecodeError as e:
        raise TrajectoryFileError(f"{path}: embedded metadata is not valid JSON: {e}") from e
    fmt = meta.get("format_version")
    if fmt != FORMAT_VERSION:
        raise TrajectoryFileError(f"{path}: file format version mismatch: file has {fmt!r}, this code reads {FORMAT_VERSION!r}")
    if expected_version is not None and meta.get("version") != expected_version:
        raise TrajectoryFileError(
            f"{path}: generator version mismatch: file has {meta.get('version')!r}, expected {expected_version!r}"
        )
    missing = [f for f in _ARRAY_FIELDS if f not in data]
    extras_keys = meta.get("extras_keys", [])
    missing += [f"extra__{k}" for k in extras_keys if f"extra__{k}" not in data]
    if missing:
        raise TrajectoryFileError(f"{path}: missing arrays {missing}")
    extras = {k: data[f"extra__{k}"] for k in extras_keys}
    ts = TrajectorySet(**{f: data[f] for f in _ARRAY_FIELDS}, metadata=meta, extras=extras)
    try:
        ts.validate(what=str(path))
    except ValueError as e:
        raise TrajectoryFileError(str(e)) from None
    return ts


# --------------------------------------------------------------------------- generation


@functools.lru_cache(maxsize=8)
def _batched_ik(tool_offset: float, n_iters: int, rot_weight: float, margin: float):
    """jit(vmap over poses (vmap over seeds (ik))): (S,3), (S,3,3), (S,R,7) -> (S,R,...)."""

    def one(p, r, q0):
        return kin.ik(p, r, q0, tool_offset=tool_offset, n_iters=n_iters, rot_weight=rot_weight, limit_margin=margin)

    return jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(0, 0, 0)))


def _resolve_collision_fn(collision_fn: Optional[CollisionFn], cfg: TrajectoryConfig) -> tuple[Optional[CollisionFn], str]:
    if collision_fn is not None:
        return collision_fn, "collision_fn argument"
    try:
        from srcp_jax.model import make_collision_checker  # noqa: PLC0415 (optional dependency)
    except Exception as e:  # ImportError, or model.py failing to import
        msg = f"skipped: srcp_jax.model.make_collision_checker not importable ({type(e).__name__}: {e})"
        warnings.warn(f"trajectory collision checking {msg}", RuntimeWarning, stacklevel=3)
        return None, msg
    if "margin" in inspect.signature(make_collision_checker).parameters:
        fn = make_collision_checker(margin=cfg.collision_margin)
    else:
        fn = make_collision_checker()
    return fn, f"srcp_jax.model.make_collision_checker(margin={cfg.collision_margin})"


class _Stats:
    def __init__(self):
        self.candidates = 0
        self.ik_calls = 0
        self.ik_problems = 0
        self.dropped_unreachable = 0
        self.waypoint_collisions = 0
        self.rejected = {"joint_limits": 0, "velocity_acceleration": 0, "collision": 0}

    def as_dict(self):
        return {
            "candidates": self.candidates,
            "ik_calls": self.ik_calls,
            "ik_problems": self.ik_problems,
            "dropped_unreachable": self.dropped_unreachable,
            "waypoint_ik_solutions_in_collision": self.waypoint_collisions,
            "rejected": dict(self.rejected),
        }


def _solve_waypoints(
    rng: np.random.Generator, cfg: TrajectoryConfig, n_wp: np.ndarray, stats: _Stats, collision_fn: Optional[CollisionFn]
):
    """IK for a batch of trajectories with n_wp[b] waypoints each.

    Returns ok (B,), q (B, K, 7), pos (B, K, 3), rot (B, K, 3, 3) (padded by repeating the last).
    """
    b, k_max = n_wp.shape[0], cfg.max_waypoints
    solve = _batched_ik(float(cfg.tool_offset), int(cfg.ik_iters), float(cfg.ik_rot_weight), float(cfg.joint_limit_margin))
    slots, n_rand = cfg.ik_slots, cfg.ik_random_seeds
    n_seeds = 3 + n_rand
    vel, acc = cfg.velocity_limits(), cfg.acceleration_limits()
    lo, hi = bf.Q_LOWER + cfg.joint_limit_margin, bf.Q_UPPER - cfg.joint_limit_margin
    q_out = np.zeros((b, k_max, 7))
    pos_out = np.zeros((b, k_max, 3))
    rot_out = np.tile(np.eye(3), (b, k_max, 1, 1))
    ok = np.ones(b, dtype=bool)
    for k in range(k_max):
        pending = np.flatnonzero(ok & (n_wp > k))
        for _ in range(cfg.ik_max_rounds):
            if pending.size == 0:
                break
            rows = pending[np.arange(slots) % pending.size]  # round-robin: every pending row gets attempts
            p = sample_positions(rng, slots, cfg)
            r = sample_orientations(rng, slots, cfg)
            prev = q_out[rows, k - 1] if k > 0 else np.tile(bf.NEUTRAL_Q, (slots, 1))
            seeds = np.empty((slots, n_seeds, 7))
            seeds[:, 0] = prev
            seeds[:, 1] = prev + rng.normal(0.0, cfg.ik_seed_noise, size=(slots, 7))
            seeds[:, 2] = bf.NEUTRAL_Q
            seeds[:, 3:] = rng.uniform(lo, hi, size=(slots, n_rand, 7))
            # float32 whatever jax_enable_x64 says. Bit-identical sets need the same x64 mode (XLA
            # compiles the two differently); across modes joints agree to ~1e-3 rad.
            res = solve(*(jnp.asarray(a, dtype=jnp.float32) for a in (p, r, seeds)))
            stats.ik_calls += 1
            stats.ik_problems += slots * n_seeds
            q_sol = np.asarray(res.q, dtype=float)
            good = (np.asarray(res.pos_err) <= cfg.ik_pos_tol) & (np.asarray(res.rot_err) <= cfg.ik_rot_tol)
            if collision_fn is not None and good.any():
                # A waypoint in collision counts as unreachable: its pose is resampled.
                hit = np.asarray(collision_fn(q_sol[good]), dtype=bool)
                stats.waypoint_collisions += int(hit.sum())
                good[good] = ~hit
            # Cost of each converged seed: segment steps from the previous waypoint (start: from neutral).
            cost = segment_steps(prev[:, None, :], q_sol, vel, acc, cfg.dt).astype(float)
            cost = cost + 1e-3 * np.abs(q_sol - prev[:, None, :]).sum(-1)  # tie-break
            cost = np.where(good, cost, np.inf)
            best = np.argmin(cost, axis=1)
            slot_ok = np.isfinite(cost[np.arange(slots), best])
            still = []
            for row in pending:
                cand = np.flatnonzero(slot_ok & (rows == row))
                if cand.size == 0:
                    still.append(row)
                    continue
                s = int(cand[0])  # first converged attempt: plain rejection sampling of the pose
                q_out[row, k] = q_sol[s, best[s]]
                pos_out[row, k] = p[s]
                rot_out[row, k] = r[s]
            pending = np.asarray(still, dtype=np.int64)
        if pending.size:
            ok[pending] = False
            stats.dropped_unreachable += int(pending.size)
    # Pad beyond n_wp by repeating the last waypoint.
    for row in range(b):
        last = int(n_wp[row]) - 1
        q_out[row, last + 1 :] = q_out[row, last]
        pos_out[row, last + 1 :] = pos_out[row, last]
        rot_out[row, last + 1 :] = rot_out[row, last]
    return ok, q_out, pos_out, rot_out


def _check_candidate(q, qd, qdd, cfg: TrajectoryConfig, collision_fn: Optional[CollisionFn]) -> Optional[str]:
    """None if feasible, else the name of the failed check."""
    if np.any(q < bf.Q_LOWER) or np.any(q > bf.Q_UPPER) or not np.all(np.isfinite(q)):
        return "joint_limits"
    tol = 1.0 + cfg.limit_tol
    if np.any(np.abs(qd) > bf.QD_LIMIT * tol) or np.any(np.abs(qdd) > bf.QDD_LIMIT * tol):
        return "velocity_acceleration"
    if collision_fn is not None:
        hit = np.asarray(collision_fn(q), dtype=bool)
        if hit.shape != (q.shape[0],):
            raise ValueError(f"collision_fn must return shape ({q.shape[0]},), got {hit.shape}")
        if hit.any():
            return "collision"
    return None


def _assemble(trajs: list[dict], cfg: TrajectoryConfig, metadata: dict) -> TrajectorySet:
    n = len(trajs)
    t_max = max((t["q"].shape[0] for t in trajs), default=1)
    k_max = cfg.max_waypoints
    q = np.zeros((n, t_max, 7))
    qd = np.zeros((n, t_max, 7))
    qdd = np.zeros((n, t_max, 7))
    lengths = np.zeros(n, dtype=np.int64)
    n_wp = np.zeros(n, dtype=np.int64)
    wq = np.zeros((n, k_max, 7))
    wsteps = np.zeros((n, k_max), dtype=np.int64)
    wpos = np.zeros((n, k_max, 3))
    wrot = np.zeros((n, k_max, 3, 3))
    for i, t in enumerate(trajs):
        length = t["q"].shape[0]
        lengths[i] = length
        q[i, :length], qd[i, :length], qdd[i, :length] = t["q"], t["qd"], t["qdd"]
        q[i, length:] = t["q"][-1]  # hold the final pose at rest
        n_wp[i] = t["n_wp"]
        wq[i], wpos[i], wrot[i] = t["wq"], t["wpos"], t["wrot"]
        wsteps[i, : t["n_wp"]] = t["wsteps"]
        wsteps[i, t["n_wp"] :] = t["wsteps"][-1]
    mask = np.arange(t_max)[None, :] < lengths[:, None]
    return TrajectorySet(q, qd, qdd, lengths, mask, n_wp, wq, wsteps, wpos, wrot, metadata=metadata, extras={})


def generate_trajectories(
    cfg: TrajectoryConfig = TrajectoryConfig(),
    n: int = 100,
    seed: int = 0,
    collision_fn: Optional[CollisionFn] = None,
    *,
    progress_fn: Optional[Callable[[int, int], None]] = None,
) -> TrajectorySet:
    """Draw n feasible random trajectories (module docstring); deterministic under `seed`.

    collision_fn(q (T, 7)) -> (T,) bool "in collision". None: use
    `srcp_jax.model.make_collision_checker(margin=cfg.collision_margin)` if importable, else skip
    collision checking with a RuntimeWarning (recorded in metadata['generator']['collision_check']).
    progress_fn(accepted, candidates) is called after every batch.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    t_start = time.perf_counter()
    collision_fn, collision_desc = _resolve_collision_fn(collision_fn, cfg)
    rng = np.random.default_rng(seed)
    stats = _Stats()
    vel, acc = cfg.velocity_limits(), cfg.acceleration_limits()
    accepted: list[dict] = []
    max_candidates = n * cfg.max_attempts_factor
    while len(accepted) < n:
        if stats.candidates >= max_candidates:
            raise RuntimeError(
                f"generated only {len(accepted)} of {n} feasible trajectories from {stats.candidates} candidates "
                f"({stats.as_dict()}); the region, orientation or collision settings are too restrictive"
            )
        n_wp = 2 + rng.integers(cfg.n_intermediate_min, cfg.n_intermediate_max + 1, size=cfg.batch_size)
        ok, wq, wpos, wrot = _solve_waypoints(rng, cfg, n_wp, stats, collision_fn)
        for b in range(cfg.batch_size):
            if len(accepted) >= n:
                break
            stats.candidates += 1
            if not ok[b]:
                continue
            k = int(n_wp[b])
            q, qd, qdd, wsteps = time_parametrize(wq[b, :k], cfg.dt, vel, acc, cfg.min_segment_duration)
            why = _check_candidate(q, qd, qdd, cfg, collision_fn)
            if why is not None:
                stats.rejected[why] += 1
                continue
            accepted.append(
                {"q": q, "qd": qd, "qdd": qdd, "n_wp": k, "wq": wq[b], "wpos": wpos[b], "wrot": wrot[b], "wsteps": wsteps}
            )
        if progress_fn is not None:
            progress_fn(len(accepted), stats.candidates)
    elapsed = time.perf_counter() - t_start
    ts = _assemble(accepted, cfg, {})
    ts.metadata = {
        "format_version": FORMAT_VERSION,
        "version": cfg.version,
        "n": n,
        "seed": int(seed),
        "dt": cfg.dt,
        "region": {
            "lo": list(cfg.region_lo),
            "hi": list(cfg.region_hi),
            "frame": "base",
            "point": f"hand +z offset {cfg.tool_offset} m",
        },
        "config": cfg.to_dict(),
        "joint_names": list(bf.JOINT_NAMES),
        "limits": {
            "q_lower": bf.Q_LOWER.tolist(),
            "q_upper": bf.Q_UPPER.tolist(),
            "qd_limit": bf.QD_LIMIT.tolist(),
            "qdd_limit": bf.QDD_LIMIT.tolist(),
            "qd_used": vel.tolist(),
            "qdd_used": acc.tolist(),
        },
        "generator": {
            "module": __name__,
            "collision_check": collision_desc,
            "elapsed_s": elapsed,
            "trajectories_per_s": n / elapsed,
            "mean_duration_s": float(ts.durations.mean()),
            "mean_steps": float((ts.lengths - 1).mean()),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "ik_dtype": "float32",
            "jax_enable_x64": bool(jax.config.jax_enable_x64),
            **stats.as_dict(),
        },
    }
    return ts


# --------------------------------------------------------------------------- named sets

_STANDARD = {
    "train": (TRAIN_SEED_BASE, TRAIN_SET_SIZE),
    "validation": (VALIDATION_SEED, VALIDATION_SET_SIZE),
    "test": (TEST_SET_SEED, TEST_SET_SIZE),
}


def standard_seed(name: str, run: int = 0) -> int:
    if name not in _STANDARD:
        raise KeyError(f"unknown standard set {name!r}; known: {', '.join(_STANDARD)}")
    if name != "train" and run != 0:
        raise ValueError(f"run only applies to 'train' (one training set per run), got run={run} for {name!r}")
    return _STANDARD[name][0] + run


def standard_set(
    name: str,
    n: Optional[int] = None,
    *,
    cfg: Optional[TrajectoryConfig] = None,
    cache_dir: Optional[PathLike] = None,
    run: int = 0,
    collision_fn: Optional[CollisionFn] = None,
) -> TrajectorySet:
    """The 'train' (seed TRAIN_SEED_BASE + run, 1000), 'validation' (VALIDATION_SEED, 100) or
    'test' (TEST_SET_SEED, 100; never for training) set. With cache_dir the set is loaded from /
    saved to `<cache_dir>/<name>[_run<r>]_n<n>_seed<seed>_<version>.npz`; a cached file whose config
    or collision check differs from the current one is regenerated (with a warning)."""
    cfg = cfg or TrajectoryConfig()
    seed = standard_seed(name, run)
    n = _STANDARD[name][1] if n is None else int(n)
    if cache_dir is None:
        ts = generate_trajectories(cfg, n, seed, collision_fn)
    else:
        run_tag = f"_run{run}" if name == "train" else ""
        path = Path(cache_dir) / f"{name}{run_tag}_n{n}_seed{seed}_{cfg.version}.npz"
        ts = None
        if path.is_file():
            try:
                cached = load(path, expected_version=cfg.version)
                same_cfg = cached.metadata.get("config") == cfg.to_dict()
                cached_cc = str(cached.metadata.get("generator", {}).get("collision_check", ""))
                if not same_cfg:
                    warnings.warn(f"{path}: cached set has a different config; regenerating", RuntimeWarning, stacklevel=2)
                elif cached_cc.startswith("skipped") and (collision_fn is not None or _collision_available()):
                    msg = f"{path}: cached set was generated without collision checking; regenerating"
                    warnings.warn(msg, RuntimeWarning, stacklevel=2)
                else:
                    ts = cached
            except (TrajectoryFileError, FileNotFoundError) as e:
                warnings.warn(f"{path}: unusable cache ({e}); regenerating", RuntimeWarning, stacklevel=2)
        if ts is None:
            ts = generate_trajectories(cfg, n, seed, collision_fn)
            ts.metadata["standard_set"] = {"name": name, "run": run}
            ts.save(path)
    ts.metadata.setdefault("standard_set", {"name": name, "run": run})
    return ts


def resolve_set(spec: str, n: Optional[int], cache_dir: Optional[PathLike]) -> TrajectorySet:
    """The trajectory set a command line names: a standard set ('train', 'validation', 'test';
    its first n, cached in cache_dir) or a saved .npz file (all of it). ValueError with a one-line
    message if it is neither or cannot be read."""
    if spec in ("train", "validation", "test"):
        return standard_set(spec, n=n, cache_dir=cache_dir)
    if not os.path.exists(spec):
        raise ValueError(f"trajectory set {spec!r} is neither train/validation/test nor an existing .npz file")
    try:
        return load(spec)
    except (ValueError, OSError) as e:
        raise ValueError(f"cannot load trajectory set {spec}: {one_line(e)}") from None


def _collision_available() -> bool:
    try:
        from srcp_jax.model import make_collision_checker  # noqa: F401, PLC0415
    except Exception:
        return False
    return True
