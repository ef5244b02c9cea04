"""The vectorised MJX environment: flexible arm + vendor ID controller + the paper's MDP.

Written for one env (`reset(rng)`, `step(state, u)`) and vmapped outside; the reset, the step
skeleton and the state's MDP fields are `envs.base.BankEnv`'s, this module supplies the physics.
Per 20 Hz step: `mdp.apply_action` (scale -> 4 Hz filter -> corrected, clipped reference), the controller's
Hermite segment and its inverse-dynamics feed-forward on the nominal rigid model (vmapped over
the inner steps, recomputed every `ff_period` ms), then a `lax.scan` over the 1 kHz inner steps
(PD on link-side encoders + smooth Coulomb friction + `mjx.step`), then reward, safety check and
the next state. The same control law and MDP functions run on the CPU real robot.

Episode convention (shared with the real-robot loop): the episode follows one reference of
length L; at step t (0 <= t <= L-2) the action corrects point t+1. `truncated` is set when point
L-1 has been reached (trajectory end: the critic bootstraps through it); `terminal` is set on a
safety abort (path tolerance, joint limit, non-finite state: no bootstrap). Every reset draws a
fresh trajectory index from the on-device bank.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from srcp_jax import baxter_facts as bf
from srcp_jax import configs
from srcp_jax import controller as ctl
from srcp_jax import mdp
from srcp_jax import model as model_lib
from srcp_jax import rigid_id
from srcp_jax.envs import common as _common
from srcp_jax.envs.base import BankEnv, EnvState, Physics
from srcp_jax.envs import physics_steps
from srcp_jax.envs import tree_step
from srcp_jax.mdp import ABORT_LIMIT, ABORT_NONE, ABORT_NONFINITE, ABORT_PATH  # noqa: F401  (re-exported codes)


@dataclasses.dataclass(frozen=True)
class RandomizationConfig(configs.Config):
    """Per-episode domain randomisation (multiplicative U(lo, hi) unless noted). Chosen from
    engineering judgement about the [S]/[E] parameters, not from the real robot's hidden
    distribution. The paper's randomisation never attaches a hand payload (the payload test stays
    unseen); `payload_kg` and `disturbance_torque` are the disturbance-rich options beyond it."""

    enabled: bool = False
    link_mass: tuple[float, ...] = (0.9, 1.1)
    sea_stiffness: tuple[float, ...] = (0.8, 1.2)
    sea_damping: tuple[float, ...] = (0.5, 2.0)
    rotor_inertia: tuple[float, ...] = (0.7, 1.4)
    motor_viscous: tuple[float, ...] = (0.5, 2.0)
    motor_coulomb: tuple[float, ...] = (0.5, 2.0)
    s1_spring_stiffness: tuple[float, ...] = (0.8, 1.2)
    s1_spring_ref_shift: tuple[float, ...] = (-0.08, 0.08)
    latency_ms: tuple[int, ...] = (0, 8)
    encoder_noise_q: float = 2e-4
    encoder_noise_qd: float = 4e-3
    # Disturbances beyond the paper (defaults: none, the paper's randomisation).
    # hand payload U(lo, hi) kg at the payload site, per episode (hi > 0 builds the payload body).
    payload_kg: tuple[float, ...] = (0.0, 0.0)
    # constant link-side torque U(-d_j, d_j) N m per joint, per episode (a payload-sized bias).
    disturbance_torque: tuple[float, ...] = (0.0,) * 7

    def __post_init__(self):
        for name in ("link_mass", "sea_stiffness", "sea_damping", "rotor_inertia", "motor_viscous", "motor_coulomb",
                     "s1_spring_stiffness", "s1_spring_ref_shift", "latency_ms", "payload_kg"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not all(np.isfinite(v)) or v[0] > v[1]:
                raise ValueError(f"RandomizationConfig.{name} must be a (lo, hi) range with lo <= hi, got {v}")
            object.__setattr__(self, name, tuple(int(x) for x in v) if name == "latency_ms" else v)
        if self.payload_kg[0] < 0:
            raise ValueError(f"RandomizationConfig.payload_kg must be >= 0 kg, got {self.payload_kg}")
        d = tuple(float(x) for x in self.disturbance_torque)
        if len(d) != 7 or not all(np.isfinite(d)) or min(d) < 0:
            raise ValueError(f"RandomizationConfig.disturbance_torque needs 7 finite values >= 0 N m, got {d}")
        object.__setattr__(self, "disturbance_torque", d)


@flax.struct.dataclass
class PhysParams:
    """The physical parameters that vary per episode (mapped onto mjx.Model fields)."""

    body_mass: jnp.ndarray
    body_inertia: jnp.ndarray
    tendon_stiffness: jnp.ndarray
    tendon_damping: jnp.ndarray
    dof_armature: jnp.ndarray
    dof_damping: jnp.ndarray
    jnt_stiffness: jnp.ndarray
    qpos_spring: jnp.ndarray
    coulomb: jnp.ndarray  # (7,)
    latency: jnp.ndarray  # () int32, inner steps
    noise_q: jnp.ndarray
    noise_qd: jnp.ndarray
    disturbance: jnp.ndarray  # (7,) constant link-side torque, N m


@flax.struct.dataclass
class MJXEnvState(EnvState):
    """`EnvState` (the MDP side) plus the MJX physics."""

    data: mjx.Data
    phys: PhysParams
    seg: tuple  # (q0, v0, q1, v1) of the last commanded segment


class MJXEnv(BankEnv):
    """Static things only: models, index arrays, configs, the trajectory bank on device."""

    State = MJXEnvState
    reset_keys = 2  # k_phys (randomisation), k_obs (encoder noise)

    def __init__(self, bank_q: np.ndarray, bank_qd: np.ndarray, bank_len: np.ndarray,
                 mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(),
                 ctl_cfg: ctl.ControllerConfig = ctl.ControllerConfig(),
                 params: model_lib.ArmParams = model_lib.ArmParams(),
                 randomization: RandomizationConfig = RandomizationConfig(),
                 path_tolerance: float = 0.35, limit_margin: float = 0.02,
                 construction: str = "rotor", ff_batch: Optional[str] = None, latency_steps: int = 0,
                 physics_step: str = "auto"):
        if ctl_cfg.kind != "id":
            raise ValueError("the MJX env runs the vendor ID controller (kind='id')")
        # command latency (inner steps) of the un-randomised env (nominal_phys); e.g. a fitted
        # simulator's (srcp_jax.physics_fit.mjx_env_kwargs). Randomisation draws its own latency.
        if not 0 <= int(latency_steps) <= ctl_cfg.substeps:
            raise ValueError(f"latency_steps must be in [0, {ctl_cfg.substeps}], got {latency_steps}")
        self.latency_steps = int(latency_steps)
        self.mdp_cfg, self.ctl_cfg, self.params, self.dr = mdp_cfg, ctl_cfg, params, randomization
        if ff_batch is None:
            ff_batch = "map" if jax.default_backend() == "cpu" else "vmap"
        if ff_batch not in ("map", "vmap"):
            raise ValueError(f"ff_batch must be 'map' or 'vmap', got {ff_batch!r}")
        self.ff_batch = ff_batch
        self.path_tolerance, self.limit_margin = path_tolerance, limit_margin
        # a random hand payload needs the payload body in the model: built at 1 kg, each episode
        # sets its mass (and inertia in proportion); the nominal parameters hold it at 0 kg
        self._payload_slot = randomization.enabled and randomization.payload_kg[1] > 0
        if self._payload_slot and params.payload_mass > 0:
            raise ValueError("a random hand payload (randomization.payload_kg) needs params.payload_mass = 0")
        build_params = params.replace(payload_mass=1.0) if self._payload_slot else params
        self.m_cpu = model_lib.load_model_from_xml(model_lib.build_mjcf(build_params, construction=construction))
        self.idx = model_lib.arm_index(self.m_cpu)
        if self.idx.serial:
            raise ValueError("the MJX env uses the 'rotor' construction (link hinge = encoder)")
        self.mx = mjx.put_model(self.m_cpu)
        # 'lean': mjx.step without the stages this model leaves empty (envs/lean_step.py; same
        # qpos/qvel); 'tree': the same physics unrolled body by body (envs/tree_step.py); 'mjx':
        # mjx.step itself; 'auto': tree on accelerators, lean on CPU (physics_steps.resolve_physics_step)
        physics_step = physics_steps.resolve_physics_step(physics_step)
        self.physics_step = physics_step
        self._physics_step = physics_steps.physics_step_fn(physics_step, self.m_cpu)
        self._gravity = tree_step.make_gravity_bias(self.m_cpu)  # the reset's static load
        self.nom_cpu = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(params))
        self.chain = rigid_id.SerialChain.from_model(self.nom_cpu)  # the feed-forward's rigid model
        self._set_bank(bank_q, bank_qd, bank_len)
        self.link_qpos = jnp.asarray(self.idx.link_qpos)
        self.link_dof = jnp.asarray(self.idx.link_dof)
        self.link_jnt = jnp.asarray(self.m_cpu.dof_jntid[self.idx.link_dof])
        self.motor_qpos = jnp.asarray(self.idx.motor_qpos)
        self.motor_dof = jnp.asarray(self.idx.motor_dof)
        # scatter-free writes for the inner loop (a gather fuses with its producer on the GPU, a
        # scatter is a kernel of its own): ctrl = tau[ctrl_src]; the env owns qfrc_applied, which
        # is the motor friction at the motor dofs and 0 elsewhere: concat(fr, 0)[frc_src]
        if self.m_cpu.nu != 7 or sorted(self.idx.actuator) != list(range(7)):
            raise ValueError("the MJX env needs exactly one actuator per arm joint")
        self._ctrl_src = np.argsort(self.idx.actuator)
        frc = np.full(self.m_cpu.nv, 14)
        frc[self.idx.motor_dof] = np.arange(7)
        frc[self.idx.link_dof] = 7 + np.arange(7)
        self._frc_src = frc
        self.payload_body = (mujoco.mj_name2id(self.m_cpu, mujoco.mjtObj.mjOBJ_BODY, "payload")
                             if self._payload_slot else -1)
        self.s1_jnt = mujoco.mj_name2id(self.m_cpu, mujoco.mjtObj.mjOBJ_JOINT, "left_s1")
        self.arm_bodies = np.array([mujoco.mj_name2id(self.m_cpu, mujoco.mjtObj.mjOBJ_BODY, n)
                                    for n in list(bf.LINK_NAMES) + ["left_hand"]])
        self.sea_tendons = np.array([mujoco.mj_name2id(self.m_cpu, mujoco.mjtObj.mjOBJ_TENDON, j + "_sea")
                                     for j in bf.JOINT_NAMES])

    # ------------------------------------------------------------------ physical parameters
    def nominal_phys(self) -> PhysParams:
        m = self.m_cpu
        p = PhysParams(
            body_mass=jnp.asarray(m.body_mass, jnp.float32), body_inertia=jnp.asarray(m.body_inertia, jnp.float32),
            tendon_stiffness=jnp.asarray(m.tendon_stiffness, jnp.float32),
            tendon_damping=jnp.asarray(m.tendon_damping, jnp.float32),
            dof_armature=jnp.asarray(m.dof_armature, jnp.float32), dof_damping=jnp.asarray(m.dof_damping, jnp.float32),
            jnt_stiffness=jnp.asarray(m.jnt_stiffness, jnp.float32), qpos_spring=jnp.asarray(m.qpos_spring, jnp.float32),
            coulomb=jnp.asarray(self.params.motor_coulomb, jnp.float32), latency=jnp.int32(self.latency_steps),
            noise_q=jnp.float32(0.0), noise_qd=jnp.float32(0.0), disturbance=jnp.zeros((7,), jnp.float32))
        if self._payload_slot:  # the slot is empty unless an episode draws a payload
            b = self.payload_body
            p = p.replace(body_mass=p.body_mass.at[b].set(0.0), body_inertia=p.body_inertia.at[b].set(0.0))
        return p

    def randomize(self, rng: jnp.ndarray) -> PhysParams:
        """Pure (model, rng) -> per-episode physical parameters."""
        p, dr = self.nominal_phys(), self.dr
        if not dr.enabled:
            return p
        ks = jax.random.split(rng, 12)

        def u(k, r, shape):
            return jax.random.uniform(k, shape, minval=r[0], maxval=r[1])

        ms = jnp.ones_like(p.body_mass).at[self.arm_bodies].set(u(ks[0], dr.link_mass, (8,)))
        md = self.motor_dof
        if self._payload_slot:
            b, kg = self.payload_body, u(ks[10], dr.payload_kg, ())
            m1 = jnp.asarray(self.m_cpu.body_inertia[b], jnp.float32)  # inertia of the 1 kg build
            p = p.replace(body_mass=p.body_mass.at[b].set(kg), body_inertia=p.body_inertia.at[b].set(kg * m1))
        dist = jnp.asarray(dr.disturbance_torque, jnp.float32) * jax.random.uniform(ks[11], (7,), minval=-1.0,
                                                                                   maxval=1.0)
        return p.replace(disturbance=dist,
            body_mass=p.body_mass * ms, body_inertia=p.body_inertia * ms[:, None],
            tendon_stiffness=p.tendon_stiffness.at[self.sea_tendons].multiply(u(ks[1], dr.sea_stiffness, (7,))),
            tendon_damping=p.tendon_damping.at[self.sea_tendons].multiply(u(ks[2], dr.sea_damping, (7,))),
            dof_armature=p.dof_armature.at[md].multiply(u(ks[3], dr.rotor_inertia, (7,))),
            dof_damping=p.dof_damping.at[md].multiply(u(ks[4], dr.motor_viscous, (7,))),
            coulomb=p.coulomb * u(ks[5], dr.motor_coulomb, (7,)),
            jnt_stiffness=p.jnt_stiffness.at[self.s1_jnt].multiply(u(ks[6], dr.s1_spring_stiffness, ())),
            qpos_spring=p.qpos_spring.at[self.link_qpos[1]].add(u(ks[7], dr.s1_spring_ref_shift, ())),
            latency=jax.random.randint(ks[8], (), dr.latency_ms[0], dr.latency_ms[1] + 1),
            noise_q=jnp.float32(dr.encoder_noise_q), noise_qd=jnp.float32(dr.encoder_noise_qd))

    def _model(self, phys: PhysParams) -> mjx.Model:
        return self.mx.replace(body_mass=phys.body_mass, body_inertia=phys.body_inertia,
                               tendon_stiffness=phys.tendon_stiffness, tendon_damping=phys.tendon_damping,
                               dof_armature=phys.dof_armature, dof_damping=phys.dof_damping,
                               jnt_stiffness=phys.jnt_stiffness, qpos_spring=phys.qpos_spring)

    # ------------------------------------------------------------------ helpers
    def _read(self, d: mjx.Data):
        return d.qpos[self.link_qpos], d.qvel[self.link_dof]

    def _encoders(self, rng, phys, q, qd):
        return _common.encoder_noise(rng, q, qd, phys.noise_q, phys.noise_qd)

    def _equilibrium(self, m: mjx.Model, q0: jnp.ndarray) -> mjx.Data:
        """Links at q0 at rest, each motor pre-deflected by the static load its SEA carries: the
        link-side gravity (RNE at zero velocity, `tree_step.make_gravity_bias`: the unrolled
        kinematics and RNE with every velocity term folded away) minus the link joints' own
        springs (the S1 assist spring). Same load as `mjx.forward`'s qfrc_bias - qfrc_passive
        (tested), without two full forward passes: a reset inside the autoreset step is compiled
        into every collection step. Only qpos is set; the derived fields of the returned Data are
        not (the next physics step starts with its own kinematics)."""
        d = mjx.make_data(m)
        qpos = d.qpos.at[self.link_qpos].set(q0).at[self.motor_qpos].set(q0)
        spring = -m.jnt_stiffness[self.link_jnt] * (q0 - m.qpos_spring[self.link_qpos])
        load = self._gravity(m, qpos)[self.link_dof] - spring
        k = m.tendon_stiffness[self.sea_tendons]
        return d.replace(qpos=qpos.at[self.motor_qpos].set(q0 + load / k))

    def nominal_inverse(self, q, qd, qdd):
        """Inverse dynamics of the nominal rigid model at one point (7,) -> (7,)."""
        return rigid_id.inverse(self.chain, q, qd, qdd)

    def feedforward(self, q_i, qd_i, qdd_i):
        """Nominal-model ID at the interpolated references (K, 7) -> (K, 7), every ff_period: the
        serial-chain RNE of `srcp_jax.rigid_id` (equal to `mujoco.mj_inverse` on the nominal rigid
        model, which the CPU real robot's controller calls; ~10x less to compile than `mjx.inverse`)."""
        cfg = self.ctl_cfg
        sel = jnp.arange(0, q_i.shape[0], cfg.ff_period)
        one = self.nominal_inverse
        args = (q_i[sel], qd_i[sel], qdd_i[sel])
        if self.ff_batch == "vmap":
            tau = jax.vmap(one)(*args)
        else:
            tau = jax.lax.map(lambda a: one(*a), args)
        ff = tau - ctl.s1_spring_estimate(cfg, q_i[sel], xp=jnp)
        return jnp.repeat(ff, cfg.ff_period, axis=0, total_repeat_length=q_i.shape[0])

    def physics_segment(self, m: mjx.Model, d: mjx.Data, phys: PhysParams, seg_prev, seg, rng):
        """Run the inner 1 kHz loop for one 20 Hz segment (lax.scan over substeps)."""
        cfg = self.ctl_cfg
        q_i, qd_i, qdd_i = ctl.segment_reference(cfg, seg_prev, seg, phys.latency, xp=jnp)
        ff = self.feedforward(q_i, qd_i, qdd_i)
        noise = phys.noise_q * jax.random.normal(rng, (cfg.substeps, 7))

        def inner(d, x):
            f, qi, qdi, n = x
            q, qd = self._read(d)
            tau = ctl.feedback_torque(cfg, f, qi, qdi, q + n, qd, xp=jnp)
            fr = -phys.coulomb * jnp.tanh(d.qvel[self.motor_dof] / self.params.coulomb_vel_eps)
            d = d.replace(ctrl=tau[self._ctrl_src],
                          qfrc_applied=jnp.concatenate([fr, phys.disturbance, jnp.zeros((1,), fr.dtype)])[self._frc_src])
            return self._physics_step(m, d), None

        d, _ = jax.lax.scan(inner, d, (ff, q_i, qd_i, noise))
        return d

    # ------------------------------------------------------------------ physics (BankEnv hooks)
    def reset_physics(self, traj, ref, k_phys, k_obs):
        """The episode's physical parameters and the links at rest at p_r(0)."""
        phys = self.randomize(k_phys)
        m = self._model(phys)
        p_r0 = ref[0]
        q0 = p_r0[:7]
        d = self._equilibrium(m, q0)
        q, qd = self._encoders(k_obs, phys, *self._read(d))
        return {"data": d, "phys": phys, "seg": (q0, p_r0[7:], q0, p_r0[7:])}, q, qd

    def step_physics(self, state: MJXEnvState, q_f, qd_f) -> Physics:
        """One 20 Hz segment of the controller and 1 kHz physics towards (q_f, q̇_f)."""
        rng, k_phys, k_obs = jax.random.split(state.rng, 3)
        m = self._model(state.phys)
        seg = (state.seg[2], state.seg[3], q_f, qd_f)
        d = self.physics_segment(m, state.data, state.phys, state.seg, seg, k_phys)
        q_true, qd_true = self._read(d)
        q, qd = self._encoders(k_obs, state.phys, q_true, qd_true)
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return Physics({"data": d, "seg": seg}, rng, q, qd, q_true, finite)
