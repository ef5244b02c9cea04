"""MJCF models of Baxter's flexible left arm, built from `srcp_jax.baxter_facts`.

Two models come from the same source:

* the **flexible model** (`build_mjcf`): every joint is a series-elastic actuator (SEA). A motor
  side (rotor inertia as `armature`, viscous friction as joint damping, Coulomb friction applied
  as a smooth force by `coulomb_friction`) drives the link side through a torsional spring
  (843 Nm/rad S0-E1, 250 Nm/rad wrists) with damping. Encoders read the link side.
  S1 carries a passive gravity-assist spring. Two MuJoCo constructions are available:

  - ``"rotor"`` (default): the link joint is an ordinary hinge (its qpos *is* the link angle);
    the rotor is a massless leaf body on the parent link with its own hinge on the same axis,
    coupled to the link hinge by a fixed tendon ``L = q_motor - q_link`` with stiffness K and
    damping D. Kinematic tree depth stays 7.
  - ``"serial"``: motor and link bodies in series; the link body's hinge measures the spring
    deflection and the link angle is ``q_motor + q_deflection``. Tree depth 14.

  Both realise the same (Spong) flexible-joint equations; `benchmarks/model_construction.py`
  compares their accuracy and throughput.

* the **nominal rigid model** (`build_nominal_mjcf`): URDF masses, rigid hinges, no SEA springs,
  no friction, no armature, no payload. The vendor controller's inverse dynamics uses it.

All uncertain ([S]/[E]) numbers are fields of `ArmParams` with documented defaults.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Callable, Optional

import mujoco
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax.configs import Config

_T7 = tuple[float, float, float, float, float, float, float]


def _t(x) -> tuple:
    return tuple(float(v) for v in np.asarray(x, dtype=float).ravel())


@dataclasses.dataclass(frozen=True)
class ArmParams(Config):
    """Physical parameters of the flexible arm. Tags as in docs/baxter_facts.md.

    Defaults (all per joint S0..W2 unless stated):
      sea_stiffness   [S] RPI model: 843 Nm/rad S0-E1, 250 Nm/rad wrists.
      sea_damping     [E] spring-side damping, Nm s/rad (SEA springs are lightly damped).
      rotor_inertia   [E] reflected rotor inertia (armature of the motor hinge), kg m^2. RPI assumes
                      1.58e-4 with gear ratio 1 (a placeholder); through a ~100:1 harmonic drive a
                      1e-4 kg m^2 rotor reflects as ~1 kg m^2. Defaults 0.8..0.03 give motor-side
                      modes of 5-15 Hz, well below the 1 kHz loop.
      motor_viscous   [E] motor-side viscous friction, Nm s/rad.
      motor_coulomb   [E] motor-side Coulomb friction, Nm (Klampt's fitted dry friction is 0-4 Nm).
      coulomb_vel_eps [E] velocity scale of the smooth Coulomb model tau = -Fc tanh(v / eps), rad/s.
      s1_spring_stiffness, s1_spring_ref [E] linear gravity-assist spring on S1:
                      tau = -k (q_s1 - q_ref). No Rethink source gives its constants; the default
                      carries ~70% of the 52.9 Nm horizontal-arm gravity load.
      link_mass_scale per link S0..W2 + hand (8): multiplies URDF masses and inertias (1 = URDF).
      payload_mass, payload_inertia (diag, kg m^2), payload_offset (m along the hand's +z): a
                      body welded to the `payload` site at the hand (0.9 kg for the paper's test).
      gripper         mount the electric gripper mass (0.36 kg) at the hand; the EE point then is
                      the gripper tool point.
      timestep        physics step, s (validated by experiments/validate_timestep.py).
    """

    sea_stiffness: _T7 = _t(bf.SEA_STIFFNESS)
    sea_damping: _T7 = (3.0, 3.0, 2.0, 2.0, 0.5, 0.5, 0.3)
    rotor_inertia: _T7 = (0.8, 0.6, 0.3, 0.3, 0.05, 0.05, 0.03)
    motor_viscous: _T7 = (2.0, 2.0, 1.5, 1.5, 0.3, 0.3, 0.15)
    motor_coulomb: _T7 = (1.0, 1.5, 1.0, 0.8, 0.3, 0.3, 0.15)
    coulomb_vel_eps: float = 0.05
    s1_spring_stiffness: float = 20.0
    s1_spring_ref: float = -1.85
    link_mass_scale: tuple = (1.0,) * 8
    payload_mass: float = 0.0
    payload_inertia: tuple = (1e-3, 1e-3, 1e-3)
    payload_offset: float = 0.05
    gripper: bool = False
    timestep: float = 0.001

    def __post_init__(self):
        for name in ("sea_stiffness", "sea_damping", "rotor_inertia", "motor_viscous", "motor_coulomb"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (7,):
                raise ValueError(f"ArmParams.{name} must have 7 values (one per joint), got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"ArmParams.{name} contains NaN/inf: {v}")
            if np.any(v < 0):
                raise ValueError(f"ArmParams.{name} must be non-negative, got {v}")
        if np.any(np.asarray(self.sea_stiffness) <= 0) or np.any(np.asarray(self.rotor_inertia) <= 0):
            raise ValueError("ArmParams.sea_stiffness and rotor_inertia must be positive")
        if len(self.link_mass_scale) != 8 or np.any(np.asarray(self.link_mass_scale) <= 0):
            raise ValueError("ArmParams.link_mass_scale needs 8 positive values (S0..W2 links + hand)")
        if not np.isfinite(self.payload_mass) or self.payload_mass < 0:
            raise ValueError(f"payload mass must be a finite non-negative number of kg, got {self.payload_mass}")
        if len(self.payload_inertia) != 3 or np.any(np.asarray(self.payload_inertia) <= 0):
            raise ValueError("ArmParams.payload_inertia needs 3 positive diagonal values")
        if not (1e-5 <= self.timestep <= 0.005):
            raise ValueError(f"ArmParams.timestep {self.timestep} s is outside [1e-5, 5e-3]")
        if self.coulomb_vel_eps <= 0:
            raise ValueError("ArmParams.coulomb_vel_eps must be positive")

    def replace(self, **kw) -> "ArmParams":
        kw = {k: (_t(v) if isinstance(v, (list, np.ndarray)) else v) for k, v in kw.items()}
        return dataclasses.replace(self, **kw)

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


# ----------------------------------------------------------------------------------------------
# XML generation


def _f(x) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.atleast_1d(x))


def _quat(rpy) -> str:
    return _f(bf.matrix_to_quat(bf.rpy_to_matrix(np.asarray(rpy))))


def _inertial(i: int, scale: float) -> str:
    m = bf.LINK_MASS[i] * scale
    inertia = bf.LINK_INERTIA[i] * scale
    ixx, ixy, ixz, iyy, iyz, izz = inertia
    return (f'<inertial pos="{_f(bf.LINK_COM[i])}" mass="{m:.10g}" '
            f'fullinertia="{_f([ixx, iyy, izz, ixy, ixz, iyz])}"/>')


# Collision capsules per link, in the link frame: (fromto (6), radius). Coarse hulls of the
# Baxter meshes; only used by the feasibility check (contacts are disabled in rollouts).
_LINK_CAPSULES = [
    ((0.0, 0.0, 0.05, 0.0, 0.0, 0.25), 0.075),  # upper shoulder
    ((0.0, 0.0, 0.0, 0.09, 0.0, 0.0), 0.07),  # lower shoulder
    ((0.0, 0.0, 0.03, 0.0, 0.0, 0.24), 0.06),  # upper elbow
    ((0.0, 0.0, 0.0, 0.08, 0.0, 0.0), 0.06),  # lower elbow
    ((0.0, 0.0, 0.03, 0.0, 0.0, 0.24), 0.05),  # upper forearm
    ((0.0, 0.0, 0.0, 0.10, 0.0, 0.0), 0.05),  # lower forearm
    ((0.0, 0.0, 0.0, 0.0, 0.0, 0.08), 0.04),  # wrist
]
TABLE_TOP_Z = -0.40  # table surface in the base frame (0.53 m above the floor); below the EE region


def build_mjcf(params: ArmParams = ArmParams(), *, construction: str = "rotor", contacts: bool = False,
               name: str = "baxter_left_arm_flexible") -> str:
    """MJCF text of the flexible arm. `contacts=True` enables collision geoms (feasibility checks)."""
    if construction not in ("rotor", "serial"):
        raise ValueError(f"unknown SEA construction {construction!r}; use 'rotor' or 'serial'")
    return _build(params, flexible=True, construction=construction, contacts=contacts, name=name)


def build_nominal_mjcf(params: ArmParams = ArmParams(), *, name: str = "baxter_left_arm_nominal") -> str:
    """The vendor's nominal rigid model: URDF masses, rigid hinges, no springs/friction/payload.

    `params` only matters for the gripper (a mounted gripper is part of the vendor's model)."""
    nominal = ArmParams(gripper=params.gripper, timestep=params.timestep)
    return _build(nominal, flexible=False, construction="rotor", contacts=False, name=name)


def _build(p: ArmParams, *, flexible: bool, construction: str, contacts: bool, name: str) -> str:
    lines = []
    add = lines.append
    flags = [] if contacts else ['contact="disable"']
    flags += ['limit="disable"', 'frictionloss="disable"']
    add(f'<mujoco model="{name}">')
    add('  <compiler angle="radian" autolimits="true"/>')
    add(f'  <option timestep="{p.timestep:.10g}" integrator="Euler" gravity="0 0 -9.81">')
    add(f'    <flag {" ".join(flags)}/>')
    add("  </option>")
    add('  <default><geom contype="0" conaffinity="0" group="3" rgba="0.6 0.1 0.1 0.4"/></default>')
    add("  <worldbody>")
    col = 'contype="1" conaffinity="1"' if contacts else 'contype="0" conaffinity="0"'
    # torso / pedestal / table (static): coarse boxes in the base frame.
    add(f'    <geom name="torso" type="box" pos="-0.05 0 0.25" size="0.14 0.16 0.35" {col} group="2"/>')
    add(f'    <geom name="pedestal" type="cylinder" pos="-0.05 0 -0.55" size="0.2 0.45" {col} group="2"/>')
    add(f'    <geom name="table" type="box" pos="0.8 0.3 {TABLE_TOP_Z - 0.02}" size="0.35 0.8 0.02" {col} group="2"/>')
    add(f'    <body name="left_arm_mount" pos="{_f(bf.ARM_MOUNT_XYZ)}" quat="{_quat(bf.ARM_MOUNT_RPY)}">')
    indent = "      "
    closers = ["    </body>"]
    for i, jn in enumerate(bf.JOINT_NAMES):
        link = bf.LINK_NAMES[i]
        pos, quat = _f(bf.JOINT_XYZ[i]), _quat(bf.JOINT_RPY[i])
        lo, hi = bf.Q_LOWER[i], bf.Q_UPPER[i]
        s1 = jn == "left_s1"
        s1_spring = (f' stiffness="{p.s1_spring_stiffness:.10g}" springref="{p.s1_spring_ref:.10g}"'
                     if (s1 and flexible) else "")
        if not flexible:
            add(f'{indent}<body name="{link}" pos="{pos}" quat="{quat}">')
            add(f'{indent}  <joint name="{jn}" axis="0 0 1" range="{lo:.10g} {hi:.10g}"/>')
        elif construction == "rotor":
            # Rotor leaf on the parent body, same axis; then the link body with the link hinge.
            add(f'{indent}<body name="{jn}_rotor" pos="{pos}" quat="{quat}">')
            add(f'{indent}  <inertial pos="0 0 0" mass="1e-4" diaginertia="1e-8 1e-8 1e-8"/>')
            add(f'{indent}  <joint name="{jn}_motor" axis="0 0 1" armature="{p.rotor_inertia[i]:.10g}" '
                f'damping="{p.motor_viscous[i]:.10g}"/>')
            add(f"{indent}</body>")
            add(f'{indent}<body name="{link}" pos="{pos}" quat="{quat}">')
            add(f'{indent}  <joint name="{jn}" axis="0 0 1" range="{lo:.10g} {hi:.10g}"{s1_spring}/>')
        else:  # serial: motor body, then link body whose hinge is the spring deflection
            add(f'{indent}<body name="{jn}_rotor" pos="{pos}" quat="{quat}">')
            add(f'{indent}  <inertial pos="0 0 0" mass="1e-4" diaginertia="1e-8 1e-8 1e-8"/>')
            add(f'{indent}  <joint name="{jn}_motor" axis="0 0 1" armature="{p.rotor_inertia[i]:.10g}" '
                f'damping="{p.motor_viscous[i]:.10g}"/>')
            add(f'{indent}  <body name="{link}">')
            add(f'{indent}    <joint name="{jn}" axis="0 0 1" stiffness="{p.sea_stiffness[i]:.10g}" '
                f'damping="{p.sea_damping[i]:.10g}"/>')
            indent += "  "
            closers.append(f"{indent[:-2]}</body>")
        add(f"{indent}  {_inertial(i, p.link_mass_scale[i])}")
        ft, r = _LINK_CAPSULES[i]
        add(f'{indent}  <geom name="{link}_col" type="capsule" fromto="{_f(ft)}" size="{r}" {col}/>')
        closers.append(f"{indent}</body>")
        indent += "  "
    # hand (fixed to the wrist) with payload site and optional gripper.
    add(f'{indent}<body name="left_hand" pos="{_f(bf.HAND_XYZ)}">')
    add(f"{indent}  {_inertial(7, p.link_mass_scale[7])}")
    add(f'{indent}  <geom name="left_hand_col" type="capsule" fromto="0 0 -0.02 0 0 0.06" size="0.045" {col}/>')
    add(f'{indent}  <site name="left_hand" pos="0 0 0"/>')
    add(f'{indent}  <site name="payload" pos="0 0 {p.payload_offset:.10g}"/>')
    add(f'{indent}  <site name="gripper_tip" pos="0 0 {bf.GRIPPER_TOOL_OFFSET:.10g}"/>')
    if p.gripper:
        add(f'{indent}  <body name="gripper" pos="0 0 0.025">')
        add(f'{indent}    <inertial pos="0 0 0.04" mass="{bf.GRIPPER_MASS:.10g}" diaginertia="3e-4 3e-4 2e-4"/>')
        add(f"{indent}  </body>")
    if flexible and p.payload_mass > 0:
        add(f'{indent}  <body name="payload" pos="0 0 {p.payload_offset:.10g}">')
        add(f'{indent}    <inertial pos="0 0 0" mass="{p.payload_mass:.10g}" diaginertia="{_f(p.payload_inertia)}"/>')
        add(f'{indent}    <geom name="payload_vis" type="sphere" size="0.04" contype="0" conaffinity="0" group="1"/>')
        add(f"{indent}  </body>")
    add(f"{indent}</body>")
    for c in reversed(closers):
        add(c)
    add("  </worldbody>")
    if contacts:
        # adjacent links always touch at their joints
        add("  <contact>")
        names = list(bf.LINK_NAMES) + ["left_hand"]
        for a, b in zip(names[:-1], names[1:]):
            add(f'    <exclude body1="{a}" body2="{b}"/>')
        add('    <exclude body1="left_upper_shoulder" body2="left_upper_elbow"/>')
        add('    <exclude body1="left_upper_shoulder" body2="world"/>')
        add("  </contact>")
    if flexible:
        if construction == "rotor":
            add("  <tendon>")
            for i, jn in enumerate(bf.JOINT_NAMES):
                add(f'    <fixed name="{jn}_sea" stiffness="{p.sea_stiffness[i]:.10g}" '
                    f'damping="{p.sea_damping[i]:.10g}" springlength="0">')
                add(f'      <joint joint="{jn}_motor" coef="1"/><joint joint="{jn}" coef="-1"/>')
                add("    </fixed>")
            add("  </tendon>")
        elif p.s1_spring_stiffness > 0:
            # serial: link angle = q_motor + q_deflection -> S1 assist spring as a tendon.
            add("  <tendon>")
            add(f'    <fixed name="left_s1_assist" stiffness="{p.s1_spring_stiffness:.10g}" '
                f'springlength="{p.s1_spring_ref:.10g}">')
            add('      <joint joint="left_s1_motor" coef="1"/><joint joint="left_s1" coef="1"/>')
            add("    </fixed>")
            add("  </tendon>")
    add("  <actuator>")
    for i, jn in enumerate(bf.JOINT_NAMES):
        target = f"{jn}_motor" if flexible else jn
        e = bf.EFFORT_LIMIT[i]
        add(f'    <motor name="{jn}" joint="{target}" ctrlrange="{-e:.10g} {e:.10g}"/>')
    add("  </actuator>")
    add("</mujoco>")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Loading and name resolution


def load_model_from_xml(xml: str, source: str = "<string>") -> mujoco.MjModel:
    """Compile MJCF text with a clear error naming the source on failure."""
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # mujoco raises ValueError with the parser's message
        raise ValueError(f"malformed MJCF in {source}: {e}") from None


def load_mjcf_file(path: str) -> mujoco.MjModel:
    import os

    if not os.path.exists(path):
        raise FileNotFoundError(f"MJCF file not found: {path}")
    with open(path) as fh:
        xml = fh.read()
    m = load_model_from_xml(xml, source=path)
    missing = [j for j in bf.JOINT_NAMES if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) < 0]
    if missing:
        raise ValueError(f"MJCF {path} lacks the Baxter joints {missing}")
    return m


@dataclasses.dataclass(frozen=True)
class ArmIndex:
    """Names resolved to index arrays once (used by every backend)."""

    link_qpos: np.ndarray  # (7,) qpos address of each link-side hinge (or deflection hinge, serial)
    link_dof: np.ndarray
    motor_qpos: np.ndarray  # (7,) empty for the nominal model
    motor_dof: np.ndarray
    actuator: np.ndarray
    hand_site: int
    tip_site: int
    serial: bool

    def link_q(self, qpos):
        """Link-side joint angle (what the encoders read)."""
        q = qpos[..., self.link_qpos]
        return q + qpos[..., self.motor_qpos] if self.serial else q

    def link_qd(self, qvel):
        v = qvel[..., self.link_dof]
        return v + qvel[..., self.motor_dof] if self.serial else v


def arm_index(m: mujoco.MjModel) -> ArmIndex:
    def jid(name):
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise KeyError(f"joint {name!r} not in model")
        return i

    link = [jid(j) for j in bf.JOINT_NAMES]
    flexible = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "left_s0_motor") >= 0
    motor = [jid(j + "_motor") for j in bf.JOINT_NAMES] if flexible else []
    serial = flexible and m.body_parentid[m.jnt_bodyid[link[0]]] == m.jnt_bodyid[motor[0]]
    act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in bf.JOINT_NAMES]
    return ArmIndex(
        link_qpos=np.array([m.jnt_qposadr[i] for i in link]),
        link_dof=np.array([m.jnt_dofadr[i] for i in link]),
        motor_qpos=np.array([m.jnt_qposadr[i] for i in motor], dtype=int),
        motor_dof=np.array([m.jnt_dofadr[i] for i in motor], dtype=int),
        actuator=np.array(act),
        hand_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "left_hand"),
        tip_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper_tip"),
        serial=bool(serial),
    )


def coulomb_friction(params: ArmParams, motor_qd, xp=np):
    """Smooth Coulomb friction on the motor side: -Fc * tanh(v / eps). xp: numpy or jax.numpy."""
    fc = xp.asarray(params.motor_coulomb)
    return -fc * xp.tanh(motor_qd / params.coulomb_vel_eps)


def static_equilibrium(m: mujoco.MjModel, idx: ArmIndex, q_link: np.ndarray, tau_motor: np.ndarray) -> np.ndarray:
    """qpos with the links at q_link and each motor displaced so the SEA carries the load.

    For the rotor construction, q_motor = q_link + tau/K where tau is the torque the spring must
    transmit (the motor torque at rest)."""
    qpos = np.zeros(m.nq)
    k = np.array([m.tendon_stiffness[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, j + "_sea")]
                  for j in bf.JOINT_NAMES]) if not idx.serial else np.asarray(
        [m.jnt_stiffness[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in bf.JOINT_NAMES])
    defl = tau_motor / k
    if idx.serial:
        qpos[idx.motor_qpos] = q_link + defl
        qpos[idx.link_qpos] = -defl
    else:
        qpos[idx.link_qpos] = q_link
        qpos[idx.motor_qpos] = q_link + defl
    return qpos


def make_collision_checker(params: Optional[ArmParams] = None, margin: float = 0.0
                           ) -> Callable[[np.ndarray], np.ndarray]:
    """Returns f(q (T,7)) -> (T,) bool: True where the arm collides with itself, the torso,
    the pedestal or the table (capsule/box geometry; adjacent links excluded)."""
    params = params or ArmParams()
    m = load_model_from_xml(_build(ArmParams(gripper=params.gripper), flexible=False, construction="rotor",
                                   contacts=True, name="baxter_collision"), "collision model")
    if margin:
        m.geom_margin[:] = margin
    d = mujoco.MjData(m)
    idx = arm_index(m)

    def check(q: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if q.shape[-1] != 7:
            raise ValueError(f"collision check expects joint positions of shape (T, 7), got {q.shape}")
        out = np.zeros(q.shape[0], dtype=bool)
        for t in range(q.shape[0]):
            d.qpos[idx.link_qpos] = q[t]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            out[t] = d.ncon > 0 and bool(np.any(d.contact.dist[: d.ncon] < margin))
        return out

    return check


def write_mjcf_files(directory: str) -> list[str]:
    """Regenerate the committed files in baxter_mjcf/ (python -m srcp_jax.model)."""
    import os

    os.makedirs(directory, exist_ok=True)
    files = {
        "baxter_left_arm.xml": build_mjcf(ArmParams()),
        "baxter_left_arm_serial.xml": build_mjcf(ArmParams(), construction="serial"),
        "baxter_left_arm_nominal.xml": build_nominal_mjcf(ArmParams()),
        "baxter_left_arm_collision.xml": _build(ArmParams(), flexible=False, construction="rotor",
                                                contacts=True, name="baxter_collision"),
    }
    paths = []
    for fn, xml in files.items():
        path = os.path.join(directory, fn)
        with open(path, "w") as fh:
            fh.write("<!-- generated by `python -m srcp_jax.model` from srcp_jax/baxter_facts.py; do not edit -->\n")
            fh.write(xml)
        paths.append(path)
    return paths


if __name__ == "__main__":
    import os

    for p in write_mjcf_files(os.path.join(os.path.dirname(os.path.dirname(__file__)), "baxter_mjcf")):
        print("wrote", p)
