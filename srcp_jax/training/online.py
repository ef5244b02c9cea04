"""Online fine-tuning on one robot: the paper's Learning Process.

One robot (anything with `reset(q0) -> Reading`, `step(q_f, qd_f) -> Reading`, `safe_stop()`:
the CPU `RealRobot`, or `LearnedRobot` below for the paper-protocol informed initialisation),
one episode per reference trajectory. At each 20 Hz step `policy.make_policy_step` (the one MDP
of `srcp_jax.mdp`) builds s(t) from the encoders, samples u ~ π(·|s) from the ACTING copy of the
actor, filters / bounds / clips it and the corrected point is sent; the next reading scores the
step (reward against the uncorrected reference) and (s, u, r, s', terminal, truncated) is stored.

Timing of learning (`OnlineConfig.update_timing`):
  * "episode_end" (default, fast mode): after each episode, utd x (transitions of the episode)
    SAC updates at minibatch 128 (`sac.update_many` in chunks). Equivalent to updating as data
    arrives because the acting actor only changes between episodes ("the weights of the actor
    network are updated after each episode"); the one difference is that the minibatches of an
    episode's updates may contain any of that episode's transitions.
  * "per_step": utd updates after every transition (as data arrives). With
    `acting_update="step"` the acting actor is also replaced after every step (an ablation).
  * timing="realtime": the robot runs at wall-clock 20 Hz in the calling thread while a learner
    thread updates concurrently (utd x transitions stored so far), so control never waits for
    learning; the acting actor is swapped only between episodes. Missed deadlines and inference
    latency are reported.

Flags all the way to the critic target: `terminal` = the robot's safety abort (path tolerance,
joint limit, divergence): no bootstrap; `truncated` = the trajectory's end, or an episode ended by
a fault that is not the policy's doing (encoder readings missing for more than
`max_missing_readings` steps, a robot exception): bootstrapped.

Faults: a non-finite reading holds the last valid observation (counted); too many in a row stop
the robot (`safe_stop`) and end the episode; a non-finite command (impossible after
`mdp.apply_action`, checked anyway) is replaced by the uncorrected reference point; every command
is within the joint / velocity limits and |q_f - q_r| <= a_max (the MDP's filter and clip).
The loop never raises on robot faults: the episode is recorded as aborted with its reason.

Persistence (run directory): `episodes/ep_XXXXXX.npz` (transitions + the episode log, written
when an episode ends: no collected data is ever lost), `ckpt/ep_XXXXXX/{agent.npz,state.json}`
(the whole agent: actor, critics, targets, the three optimiser states, log_alpha, update rng and
counter; counters, configs, acting actor; `ckpt/latest` replaced atomically). The replay buffer is
rebuilt from the episode files on resume (the last `replay_capacity` transitions, in order), so a
run killed at any moment (SIGKILL) resumes from its last checkpoint losing at most the episode in
flight. RNG: episode e uses `fold_in(PRNGKey(seed), e)` for its actions and
`np.random.default_rng([seed, e])` for its minibatch indices, so a resumed run equals an
uninterrupted one (given a deterministic robot).

The library never logs: `progress_fn(kind, episode, metrics)` receives 'train' / 'eval' dicts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation
from srcp_jax import mdp
from srcp_jax import policy as policy_lib
from srcp_jax.configs import check_fields
from srcp_jax.agents import sac
from srcp_jax.agents.replay import HostReplay, Transition
from srcp_jax.training import checkpoint as ckpt_lib

ONLINE_FORMAT = "srcp_jax.online/1"
UPDATE_TIMINGS = ("episode_end", "per_step")
ACTING_UPDATES = ("episode", "step")
TIMINGS = ("fast", "realtime")
_CHUNK = 8  # updates per `update_many` call (fixed shape: one compile)


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Data flow of the online loop (the SAC maths is `SACConfig`; its batch_size (128),
    learning_starts, replay_capacity are the online defaults and are used as they are)."""

    episodes: int = 1000  # training trajectories on the robot
    utd: int = 1  # SAC updates per transition (the paper's replay ratio 1)
    lr_period_episodes: float = 100.0  # triangular LR full cycle, in episodes (-> updates, below)
    update_timing: str = "episode_end"
    acting_update: str = "episode"  # "episode" (paper) | "step" (ablation; needs per_step updates)
    timing: str = "fast"  # "fast" (simulated time) | "realtime" (wall-clock 20 Hz, learner thread)
    eval_every: int = 50  # episodes; 0 disables periodic evaluation
    eval_trajectories: int = 10  # validation trajectories per evaluation (never the test set)
    checkpoint_every: int = 1  # episodes
    keep_checkpoints: int = 2
    max_missing_readings: int = 3  # consecutive non-finite readings before the robot is stopped
    seed: int = 0

    def __post_init__(self):
        errs = []
        for name in ("episodes", "utd", "checkpoint_every", "keep_checkpoints", "eval_trajectories"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                errs.append(f"{name} must be a positive int, got {v!r}")
        for name in ("eval_every", "max_missing_readings", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                errs.append(f"{name} must be an int >= 0, got {v!r}")
        if not (isinstance(self.lr_period_episodes, (int, float)) and self.lr_period_episodes > 0):
            errs.append(f"lr_period_episodes must be > 0, got {self.lr_period_episodes!r}")
        if self.update_timing not in UPDATE_TIMINGS:
            errs.append(f"update_timing must be one of {UPDATE_TIMINGS}, got {self.update_timing!r}")
        if self.acting_update not in ACTING_UPDATES:
            errs.append(f"acting_update must be one of {ACTING_UPDATES}, got {self.acting_update!r}")
        if self.timing not in TIMINGS:
            errs.append(f"timing must be one of {TIMINGS}, got {self.timing!r}")
        if self.acting_update == "step" and (self.update_timing != "per_step" or self.timing != "fast"):
            errs.append("acting_update='step' needs update_timing='per_step' and timing='fast'")
        if errs:
            raise ValueError("invalid OnlineConfig: " + "; ".join(errs))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "OnlineConfig":
        check_fields(cls, d)
        return cls(**dict(d))


# ------------------------------------------------------------------------------------------------
# One episode on the robot
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class EpisodeResult:
    transitions: dict  # name -> (n, ...) float32 arrays (Transition fields); n may be 0
    log: evaluation.EpisodeLog
    u: np.ndarray  # (n, 14) raw actions
    a_applied: np.ndarray  # (n, 14) filtered, rescaled corrections
    clipped: np.ndarray  # (n,) fraction of the 14 dims changed by a clip
    reward: np.ndarray  # (n,)
    missing_readings: int
    fallback_commands: int
    latencies_s: np.ndarray  # (n,) policy call latency
    missed_deadlines: int
    robot_time_s: float
    abort_kind: str  # "", "safety", "fault"


def _finite(*xs) -> bool:
    return all(bool(np.all(np.isfinite(x))) for x in xs)


def run_episode(robot, step_fn, mdp_cfg: mdp.MDPConfig, actor_params, q_ref: np.ndarray, qd_ref: np.ndarray, key, *,
                max_missing_readings: int = 3, realtime: bool = False, period_s: float = 0.05,
                on_transition: Optional[Callable[[int, dict], Any]] = None) -> EpisodeResult:
    """Execute one reference trajectory with the policy (see module docstring).

    step_fn: `policy.make_policy_step(sac_cfg, mdp_cfg, deterministic)`. on_transition(t, transition_dict) is called as each
    transition completes and may return new actor params for the next step (acting_update='step')
    or None."""
    q_ref = np.asarray(q_ref, np.float64)
    qd_ref = np.asarray(qd_ref, np.float64)
    L = q_ref.shape[0]
    if q_ref.ndim != 2 or q_ref.shape[1] != 7 or qd_ref.shape != q_ref.shape or L < 2:
        raise ValueError(f"run_episode expects q_ref, qd_ref of shape (T >= 2, 7), got {q_ref.shape}, {qd_ref.shape}")
    ref = policy_lib.padded_reference(q_ref, qd_ref)
    q_obs = np.full((L, 7), np.nan)
    qd_obs = np.full((L, 7), np.nan)
    q_cmd, qd_cmd = q_ref.copy(), qd_ref.copy()
    obs_l, u_l, a_l, r_l, term_l, trunc_l, clip_l, lat_l = [], [], [], [], [], [], [], []
    missing = consecutive = fallback = missed = 0
    abort_kind, reason, aborted = "", "", False

    rd = robot.reset(q_ref[0])
    if not _finite(rd.q, rd.qd):
        raise RuntimeError("robot.reset returned a non-finite reading")
    last_valid = (np.asarray(rd.q, np.float64), np.asarray(rd.qd, np.float64))
    q_obs[0], qd_obs[0] = last_valid
    carry = mdp.carry_init(mdp_cfg, ref[0][0], ref[1][0])
    hist = mdp.history_init(jnp.zeros(14, jnp.float32))
    a_prev = jnp.zeros(14, jnp.float32)
    n_reached = 1
    t_wall0 = time.perf_counter()
    for t in range(L):
        # ---- observe point t, score step t-1, act for t+1 (one jitted call) -------------------------
        t_call = time.perf_counter()
        hist, carry, a_applied, packed = step_fn(actor_params, hist, carry, a_prev, np.concatenate(last_valid),
                                                 np.bool_(t == 0), *ref, np.int32(t), key)
        out = policy_lib.unpack(np.asarray(packed))
        obs, r = out["obs"], out["reward"]
        lat_l.append(time.perf_counter() - t_call)
        if t > 0:  # complete transition t-1
            tr = {"obs": obs_l[-1], "action_u": u_l[-1], "reward": np.float32(r), "next_obs": obs,
                  "terminal": np.float32(abort_kind == "safety"),
                  "truncated": np.float32(abort_kind != "safety" and (aborted or t == L - 1))}
            r_l.append(float(r))
            term_l.append(tr["terminal"])
            trunc_l.append(tr["truncated"])
            if on_transition is not None:
                new_params = on_transition(t - 1, tr)
                if new_params is not None:
                    actor_params = new_params
        if aborted or t == L - 1:
            break
        u_np, q_f, qd_f = out["u"][:mdp.action_dim(mdp_cfg)], out["q_f"].astype(np.float64), out["qd_f"].astype(np.float64)
        if not _finite(q_f, qd_f):  # cannot happen after apply_action; never send it anyway
            fallback += 1
            q_f, qd_f = q_ref[t + 1].copy(), qd_ref[t + 1].copy()
        obs_l.append(obs)
        u_l.append(u_np)
        a_l.append(out["a_applied"])
        clip_l.append(out["clipped"])
        a_prev = a_applied
        if realtime:  # the command for point t+1 is due one period after reading t
            deadline = t_wall0 + (t + 1) * period_s
            now = time.perf_counter()
            if now > deadline:
                missed += 1
            else:
                time.sleep(deadline - now)
        q_cmd[t + 1], qd_cmd[t + 1] = q_f, qd_f
        try:
            rd = robot.step(q_f, qd_f)
        except Exception as e:  # a driver error: stop safely, keep the data, never crash the loop
            try:
                robot.safe_stop()
            except Exception:
                pass
            aborted, abort_kind, reason = True, "fault", f"robot error: {type(e).__name__}: {e}"
            break
        n_reached = t + 2
        if _finite(rd.q, rd.qd):
            last_valid = (np.asarray(rd.q, np.float64), np.asarray(rd.qd, np.float64))
            consecutive = 0
        else:
            missing += 1
            consecutive += 1
        q_obs[t + 1], qd_obs[t + 1] = last_valid
        if rd.aborted:
            aborted, abort_kind, reason = True, "safety", rd.abort_reason
        elif consecutive > max_missing_readings:
            robot.safe_stop()
            aborted, abort_kind, reason = True, "fault", f"encoder: {consecutive} consecutive missing readings"
    n = len(r_l)
    if abort_kind == "fault" and n:
        trunc_l[-1] = np.float32(1.0)  # ended by a fault, not by the policy: bootstrap
    obs_a = np.asarray(obs_l[:n], np.float32).reshape(n, -1)
    next_obs = np.concatenate([obs_a[1:], obs[None]], 0) if n else obs_a
    transitions = {"obs": obs_a, "action_u": np.asarray(u_l[:n], np.float32).reshape(n, -1),
                   "reward": np.asarray(r_l, np.float32), "next_obs": np.asarray(next_obs, np.float32),
                   "terminal": np.asarray(term_l, np.float32), "truncated": np.asarray(trunc_l, np.float32)}
    log = evaluation.EpisodeLog(q_ref, qd_ref, q_obs, qd_obs, q_cmd, qd_cmd, n_reached, aborted, reason)
    return EpisodeResult(transitions=transitions, log=log, u=transitions["action_u"],
                         a_applied=np.asarray(a_l[:n], np.float32).reshape(n, -1),
                         clipped=np.asarray(clip_l[:n], np.float32), reward=transitions["reward"],
                         missing_readings=missing, fallback_commands=fallback,
                         latencies_s=np.asarray(lat_l, np.float64), missed_deadlines=missed,
                         robot_time_s=(n_reached - 1) * period_s, abort_kind=abort_kind)


# ------------------------------------------------------------------------------------------------
# Episode metrics
# ------------------------------------------------------------------------------------------------


def episode_metrics(res: EpisodeResult, mdp_cfg: mdp.MDPConfig, ee: Optional[evaluation.EEKinematics] = None) -> dict:
    """Tracking (Table I definitions, sampled actions), reward, smoothness and safety of one episode."""
    err = evaluation.episode_errors(res.log, ee)
    out = {"sum_error_1e-2rad": float(np.sum(err["joint_err"]) * 100),
           "vel_error_sum": float(np.sum(err["joint_vel_err"])),
           "reward_mean": float(res.reward.mean()) if res.reward.size else float("nan"),
           "steps": int(res.reward.size), "aborted": bool(res.log.aborted), "abort_kind": res.abort_kind,
           "abort_reason": res.log.abort_reason, "missing_readings": res.missing_readings,
           "fallback_commands": res.fallback_commands, "missed_deadlines": res.missed_deadlines,
           "robot_time_s": res.robot_time_s}
    if ee is not None:
        out["ee_error_cm"] = float(err["ee_err"] * 100)
    out.update(evaluation.smoothness(res.log, u=res.u, a_applied=res.a_applied, a_max=np.asarray(mdp.a_max(mdp_cfg)),
                                     clipped=res.clipped))
    lat = res.latencies_s[1:] * 1e3
    out["latency_ms_mean"] = float(lat.mean()) if lat.size else float("nan")
    out["latency_ms_max"] = float(lat.max()) if lat.size else float("nan")
    return out


# ------------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class OnlineState:
    agent: sac.SACAgent
    acting_params: Any
    episode: int  # episodes completed
    transitions: int  # transitions stored in total
    updates: int  # SAC updates done
    robot_time_s: float  # robot time of training episodes
    eval_robot_time_s: float
    wall_s: float  # wall-clock of all invocations so far
    sac_cfg: sac.SACConfig
    mdp_cfg: mdp.MDPConfig
    ocfg: OnlineConfig
    info: dict  # free-form: init, robot, trajectories


def _ckpt_dir(run_dir) -> Path:
    return Path(run_dir) / "ckpt"


def is_online_checkpoint(path) -> bool:
    latest = Path(path) / "latest"
    if not latest.is_file():
        return False
    state = Path(path) / latest.read_text().strip() / "state.json"
    return state.is_file() and json.loads(state.read_text()).get("format") == ONLINE_FORMAT


def save_checkpoint(run_dir, st: OnlineState, keep: int = 2) -> Path:
    root = _ckpt_dir(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    name = f"ep_{st.episode:06d}"
    tmp = root / f".tmp_{name}_{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    flat = dict(ckpt_lib._to_numpy({"agent": st.agent, "acting": st.acting_params}))
    np.savez(tmp / "agent.npz", **{k.replace("/", "|"): v for k, v in flat.items()})
    state = {"format": ONLINE_FORMAT, "episode": st.episode, "transitions": st.transitions, "updates": st.updates,
             "robot_time_s": st.robot_time_s, "eval_robot_time_s": st.eval_robot_time_s, "wall_s": st.wall_s,
             "configs": {"sac": st.sac_cfg.to_dict(), "mdp": st.mdp_cfg.to_dict(), "online": st.ocfg.to_dict()},
             "mdp_config_hash": st.mdp_cfg.config_hash(), "info": st.info, "jax_version": jax.__version__}
    (tmp / "state.json").write_text(json.dumps(state, indent=1, default=str))
    final = root / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    latest_tmp = root / f".latest_{os.getpid()}"
    latest_tmp.write_text(name)
    os.replace(latest_tmp, root / "latest")
    old = sorted(p for p in root.glob("ep_*") if p.is_dir() and p.name != name)
    for p in old[:max(0, len(old) - (keep - 1))]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def load_checkpoint(path) -> OnlineState:
    """The latest online checkpoint of `path` (a run directory or its `ckpt/`); clear errors on
    missing or corrupt files."""
    p = Path(path)
    root = p if (p / "latest").is_file() else _ckpt_dir(p)
    latest = root / "latest"
    if not latest.is_file():
        raise ckpt_lib.CheckpointError(f"no online checkpoint in {path} (missing {latest})")
    d = root / latest.read_text().strip()
    try:
        state = json.loads((d / "state.json").read_text())
        if state.get("format") != ONLINE_FORMAT:
            raise ckpt_lib.CheckpointError(f"{d}: not an online checkpoint (format {state.get('format')!r})")
        sac_cfg = sac.SACConfig.from_dict(state["configs"]["sac"])
        mdp_cfg = mdp.MDPConfig.from_dict(state["configs"]["mdp"])
        ocfg = OnlineConfig.from_dict(state["configs"]["online"])
        with np.load(d / "agent.npz") as f:
            flat = {k.replace("|", "/"): f[k] for k in f.files}
    except ckpt_lib.CheckpointError:
        raise
    except Exception as e:
        raise ckpt_lib.CheckpointError(f"corrupt online checkpoint {d}: {type(e).__name__}: {e}") from None
    agent_shape = jax.eval_shape(lambda: sac.create_agent(jax.random.PRNGKey(0), sac_cfg))
    template = {"agent": agent_shape, "acting": agent_shape.actor_params}
    tree = ckpt_lib._fill(template, flat, d, "online agent")
    return OnlineState(agent=tree["agent"], acting_params=tree["acting"], episode=int(state["episode"]),
                       transitions=int(state["transitions"]), updates=int(state["updates"]),
                       robot_time_s=float(state["robot_time_s"]), eval_robot_time_s=float(state["eval_robot_time_s"]),
                       wall_s=float(state["wall_s"]), sac_cfg=sac_cfg, mdp_cfg=mdp_cfg, ocfg=ocfg,
                       info=state.get("info", {}))


def save_episode(run_dir, episode: int, res: EpisodeResult, metrics: dict) -> Path:
    d = Path(run_dir) / "episodes"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"ep_{episode:06d}.npz"
    tmp = d / f".tmp_ep_{episode:06d}_{os.getpid()}.npz"
    lg = res.log
    with open(tmp, "wb") as fh:
        np.savez(fh, **{f"tr_{k}": v for k, v in res.transitions.items()},
                 q_ref=lg.q_ref, qd_ref=lg.qd_ref, q_obs=lg.q_obs, qd_obs=lg.qd_obs, q_cmd=lg.q_cmd, qd_cmd=lg.qd_cmd,
                 n_reached=lg.n_reached, aborted=lg.aborted, abort_reason=lg.abort_reason,
                 a_applied=res.a_applied, metrics=json.dumps(metrics, default=float))
    os.replace(tmp, path)
    return path


def load_episode_transitions(path) -> dict:
    with np.load(path) as f:
        return {k[3:]: f[k] for k in f.files if k.startswith("tr_")}


def rebuild_replay(run_dir, episodes: int, capacity: int, obs_size: int, action_size: int) -> HostReplay:
    """The replay buffer of a run after `episodes` episodes, from its episode files (in order)."""
    buf = HostReplay(capacity, obs_size, action_size)
    d = Path(run_dir) / "episodes"
    for e in range(episodes):
        p = d / f"ep_{e:06d}.npz"
        if not p.is_file():
            raise ckpt_lib.CheckpointError(f"cannot rebuild the replay buffer: missing episode file {p}")
        tr = load_episode_transitions(p)
        if tr["reward"].size:
            buf.add(Transition(**tr))
    return buf


# ------------------------------------------------------------------------------------------------
# The trainer
# ------------------------------------------------------------------------------------------------


def resolve_sac_config(sac_cfg: sac.SACConfig, ocfg: OnlineConfig, mean_episode_steps: float) -> sac.SACConfig:
    """The online SACConfig: the triangular LR's full cycle = lr_period_episodes episodes, in
    updates (utd x mean episode length per episode)."""
    period = max(1, int(round(ocfg.lr_period_episodes * ocfg.utd * mean_episode_steps)))
    return dataclasses.replace(sac_cfg, lr_period_updates=period)


def init_agent(kind: str, sac_cfg: sac.SACConfig, seed: int, checkpoint: Optional[str] = None, seed_index: int = 0,
               keep_optimizer: bool = False, keep_lr_phase: bool = False):
    """(agent, mdp_cfg or None, info) for init kind 'random' | 'checkpoint' (a pretraining or
    online checkpoint: actor, critics, targets, alpha carried by `checkpoint.handoff`)."""
    if kind == "random":
        return sac.create_agent(jax.random.PRNGKey(seed), sac_cfg), None, {"init": "random"}
    if kind != "checkpoint":
        raise ValueError(f"init must be 'random' or 'checkpoint', got {kind!r}")
    if not checkpoint:
        raise ValueError("init='checkpoint' needs a checkpoint path")
    pre, mdp_cfg = policy_lib.load_agent_any(checkpoint, seed_index)
    cfg = dataclasses.replace(sac_cfg, **{k: getattr(pre.cfg, k) for k in ckpt_lib._NETWORK_FIELDS})
    h = ckpt_lib.handoff(pre, keep_optimizer=keep_optimizer, keep_lr_phase=keep_lr_phase, cfg=cfg,
                         rng=jax.random.PRNGKey(seed))
    return h.agent, mdp_cfg, {"init": "checkpoint", "checkpoint": str(checkpoint), "seed_index": seed_index,
                              "keep_optimizer": keep_optimizer, "keep_lr_phase": keep_lr_phase,
                              "pretrained_alpha": float(pre.alpha)}


class OnlineTrainer:
    """Fine-tunes one agent on one robot over a training TrajectorySet; evaluates the mode on a
    validation set every `eval_every` episodes. `run_dir` holds checkpoints and episode files."""

    def __init__(self, robot, train_set, eval_set, run_dir, *, agent: Optional[sac.SACAgent] = None,
                 sac_cfg: sac.SACConfig = sac.SACConfig(), mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(),
                 ocfg: OnlineConfig = OnlineConfig(), info: Optional[dict] = None, resume: bool = False,
                 ee: Optional[evaluation.EEKinematics] = None):
        self.robot = robot
        self.train_set, self.eval_set = train_set, eval_set
        self.run_dir = Path(run_dir)
        self.ee = ee if ee is not None else evaluation.EEKinematics()
        lengths = np.asarray(train_set.lengths)
        if lengths.size == 0:
            raise ValueError("the training trajectory set is empty")
        if resume and (_ckpt_dir(self.run_dir) / "latest").is_file():
            st = load_checkpoint(self.run_dir)
            # the checkpoint's MDP (and SAC) config wins: a policy never runs with another state scaling
            if st.ocfg.seed != ocfg.seed:
                raise ValueError(f"resume: run seed {st.ocfg.seed} != requested {ocfg.seed}")
            # only the number of episodes / evaluation cadence may change on resume
            st.ocfg = dataclasses.replace(st.ocfg, episodes=ocfg.episodes, eval_every=ocfg.eval_every,
                                          eval_trajectories=ocfg.eval_trajectories)
            self.state = st
            self.replay = rebuild_replay(self.run_dir, st.episode, st.sac_cfg.replay_capacity, st.sac_cfg.obs_size,
                                         st.sac_cfg.action_size)
            self.resumed = True
        else:
            if resume is False and (_ckpt_dir(self.run_dir) / "latest").is_file():
                raise FileExistsError(f"{self.run_dir} already holds an online run; pass resume=True (CLI --resume) "
                                      f"or choose another run directory (nothing was overwritten)")
            cfg = resolve_sac_config(agent.cfg if agent is not None else sac_cfg, ocfg, float(np.mean(lengths - 1)))
            if agent is None:
                agent = sac.create_agent(jax.random.PRNGKey(ocfg.seed), cfg)
            else:
                agent = agent.replace(cfg=cfg)
            self.state = OnlineState(agent=agent, acting_params=agent.actor_params, episode=0, transitions=0,
                                     updates=0, robot_time_s=0.0, eval_robot_time_s=0.0, wall_s=0.0, sac_cfg=cfg,
                                     mdp_cfg=mdp_cfg, ocfg=ocfg, info=dict(info or {}))
            self.replay = HostReplay(cfg.replay_capacity, cfg.obs_size, cfg.action_size)
            self.resumed = False
        st = self.state
        self._train_step = policy_lib.make_policy_step(st.sac_cfg, st.mdp_cfg, False)
        self._eval_step = policy_lib.make_policy_step(st.sac_cfg, st.mdp_cfg, True)
        self._order = np.random.default_rng([st.ocfg.seed, 7]).permutation(len(lengths))
        self._lock = threading.Lock()

    # -- helpers -------------------------------------------------------------------------------------
    def _traj(self, ts, i):
        L = int(ts.lengths[i])
        return np.asarray(ts.q[i, :L]), np.asarray(ts.qd[i, :L])

    def _updates(self, agent, n: int, rng: np.random.Generator):
        """n SAC updates on uniform minibatches of the host replay (chunks of _CHUNK, then singles).
        Metrics (one dict per chunk, its mean, and per single update) are fetched once at the end,
        so the updates are dispatched without waiting for each other."""
        B = agent.cfg.batch_size
        device_metrics = []
        done = 0
        while n - done >= _CHUNK:
            batch = self.replay.sample(rng, B * _CHUNK)
            batches = jax.tree.map(lambda x: jnp.asarray(x.reshape((_CHUNK, B) + x.shape[1:])), batch)
            agent, m = sac.update_many(agent, batches)
            device_metrics.append(m)
            done += _CHUNK
        while done < n:
            agent, m = sac.update(agent, jax.tree.map(jnp.asarray, self.replay.sample(rng, B)))
            device_metrics.append(m)
            done += 1
        out_metrics = [jax.tree.map(lambda x: np.asarray(x).mean() if np.ndim(x) else np.asarray(x), m)
                       for m in jax.device_get(device_metrics)]
        return agent, out_metrics

    def evaluate(self) -> dict:
        """The acting policy's MODE on the first `eval_trajectories` validation trajectories."""
        st = self.state
        n = min(st.ocfg.eval_trajectories, len(self.eval_set.lengths))
        per, sm, robot_t = [], [], 0.0
        for i in range(n):
            q, qd = self._traj(self.eval_set, i)
            res = run_episode(self.robot, self._eval_step, st.mdp_cfg, st.agent.actor_params, q, qd, jax.random.PRNGKey(0),
                              max_missing_readings=st.ocfg.max_missing_readings)
            per.append(evaluation.episode_errors(res.log, self.ee))
            sm.append(evaluation.smoothness(res.log, u=res.u, a_applied=res.a_applied,
                                            a_max=np.asarray(mdp.a_max(st.mdp_cfg)), clipped=res.clipped))
            robot_t += res.robot_time_s
        st.eval_robot_time_s += robot_t
        s = evaluation.summarize(per)
        out = {"sum_error_1e-2rad": s["sum_error_1e-2rad"], "ee_error_cm": s.get("ee_error_cm", float("nan")),
               "aborts": s["aborts"], "n": n,
               "vel_error_sum": float(np.sum(s["per_joint_vel_error"])),
               "per_joint_error_1e-2rad": s["per_joint_error_1e-2rad"]}
        for k in sm[0]:
            out[k] = float(np.mean([x[k] for x in sm]))
        return out

    def warmup(self) -> float:
        """Compile the policy steps (every padding bucket of the trajectory sets) and the SAC update
        before the robot moves, so the real-time loop never waits for a compile. Returns seconds."""
        t0 = time.perf_counter()
        st = self.state
        lengths = np.concatenate([np.asarray(self.train_set.lengths), np.asarray(self.eval_set.lengths)])
        buckets = sorted({int(-(-int(L) // policy_lib.PAD_BUCKET)) for L in lengths})
        p_o = np.concatenate([bf.NEUTRAL_Q, np.zeros(7)]).astype(np.float32)
        hist = mdp.history_init(jnp.asarray(p_o))
        for b in buckets:
            L = b * policy_lib.PAD_BUCKET
            ref = policy_lib.padded_reference(np.tile(bf.NEUTRAL_Q, (L, 1)), np.zeros((L, 7)))
            carry = mdp.carry_init(st.mdp_cfg, ref[0][0], ref[1][0])
            for fn in (self._train_step, self._eval_step):
                jax.block_until_ready(fn(st.acting_params, hist, carry, jnp.zeros(14, jnp.float32), p_o, np.bool_(True),
                                         *ref, np.int32(0), jax.random.PRNGKey(0)))
        B = st.sac_cfg.batch_size
        batch = Transition(obs=jnp.zeros((B, 112)), action_u=jnp.full((B, st.sac_cfg.action_size), 0.5), reward=jnp.zeros(B),
                           next_obs=jnp.zeros((B, 112)), terminal=jnp.zeros(B), truncated=jnp.zeros(B))
        jax.block_until_ready(sac.update(st.agent, batch)[0].step)  # result discarded
        return time.perf_counter() - t0

    # -- main loop -----------------------------------------------------------------------------------
    def train(self, progress_fn: Optional[Callable[[str, int, dict], None]] = None,
              time_limit_s: Optional[float] = None, stop_after_episodes: Optional[int] = None) -> OnlineState:
        st = self.state
        t_start = time.perf_counter()
        wall0 = st.wall_s
        ocfg = st.ocfg
        if st.episode == 0 and ocfg.eval_every and progress_fn is not None:
            progress_fn("eval", 0, self.evaluate())
        if ocfg.timing == "realtime":
            self.warmup()
        learner = _Learner(self) if ocfg.timing == "realtime" else None
        try:
            ran = 0
            while st.episode < ocfg.episodes:
                if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
                    break
                if stop_after_episodes is not None and ran >= stop_after_episodes:
                    break
                e = st.episode
                q, qd = self._traj(self.train_set, int(self._order[e % len(self._order)]))
                key = jax.random.fold_in(jax.random.PRNGKey(ocfg.seed), e)
                rng = np.random.default_rng([ocfg.seed, e])
                per_step_metrics = []
                on_tr = None
                if learner is not None:
                    learner.begin_episode(rng)
                    on_tr = learner.add
                elif ocfg.update_timing == "per_step":
                    def on_tr(t, tr, rng=rng, acc=per_step_metrics):
                        with self._lock:
                            self.replay.add(Transition(**tr))
                            st.transitions += 1
                        if len(self.replay) >= st.sac_cfg.learning_starts:
                            st.agent, m = self._updates(st.agent, ocfg.utd, rng)
                            st.updates += ocfg.utd
                            acc.extend(m)
                        return st.agent.actor_params if ocfg.acting_update == "step" else None
                res = run_episode(self.robot, self._train_step, st.mdp_cfg, st.acting_params, q, qd, key,
                                  max_missing_readings=ocfg.max_missing_readings,
                                  realtime=ocfg.timing == "realtime", on_transition=on_tr)
                n_new = int(res.reward.size)
                upd_metrics = per_step_metrics
                if learner is not None:
                    st.agent, upd_metrics = learner.end_episode()
                elif ocfg.update_timing == "episode_end":
                    if n_new:
                        self.replay.add(Transition(**res.transitions))
                    st.transitions += n_new
                    if len(self.replay) >= st.sac_cfg.learning_starts and n_new:
                        st.agent, upd_metrics = self._updates(st.agent, ocfg.utd * n_new, rng)
                        st.updates += ocfg.utd * n_new
                st.acting_params = st.agent.actor_params  # the acting copy changes between episodes
                st.robot_time_s += res.robot_time_s
                m = episode_metrics(res, st.mdp_cfg, self.ee)
                m.update({"episode": e, "transitions": st.transitions, "updates": st.updates,
                          "robot_time_s_total": st.robot_time_s, "alpha": float(st.agent.alpha)})
                if upd_metrics:
                    for k in ("critic_loss", "actor_loss", "entropy", "q_mean", "lr"):
                        m[k] = float(np.mean([x[k] for x in upd_metrics]))
                save_episode(self.run_dir, e, res, m)
                st.episode = e + 1
                ran += 1
                st.wall_s = wall0 + time.perf_counter() - t_start
                m["wall_s"] = st.wall_s
                if progress_fn is not None:
                    progress_fn("train", st.episode, m)
                if ocfg.eval_every and st.episode % ocfg.eval_every == 0 and progress_fn is not None:
                    ev = self.evaluate()
                    ev["robot_time_s_total"] = st.robot_time_s
                    progress_fn("eval", st.episode, ev)
                if st.episode % ocfg.checkpoint_every == 0 or st.episode == ocfg.episodes:
                    save_checkpoint(self.run_dir, st, keep=ocfg.keep_checkpoints)
        finally:
            if learner is not None:
                learner.stop()
        st.wall_s = wall0 + time.perf_counter() - t_start
        save_checkpoint(self.run_dir, st, keep=ocfg.keep_checkpoints)
        return st


class _Learner:
    """Real-time mode: SAC updates in a background thread while the robot runs at 20 Hz."""

    def __init__(self, trainer: OnlineTrainer):
        self.tr = trainer
        self.st = trainer.state
        self.agent = self.st.agent
        self.metrics: list = []
        self.target = self.done = self.st.updates  # continue the counts of earlier episodes / invocations
        self.rng = np.random.default_rng(0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="srcp-learner", daemon=True)
        self._thread.start()

    def begin_episode(self, rng):
        with self.tr._lock:
            self.rng = rng
            self.metrics = []

    def add(self, t, tr):  # called from the control loop: store, schedule utd updates, never block long
        with self.tr._lock:
            self.tr.replay.add(Transition(**tr))
            self.st.transitions += 1
            if len(self.tr.replay) >= self.st.sac_cfg.learning_starts:
                self.target += self.st.ocfg.utd
        return None

    def _run(self):
        B = self.st.sac_cfg.batch_size
        while not self._stop.is_set():
            with self.tr._lock:
                pending = self.target - self.done
                batch = self.tr.replay.sample(self.rng, B) if pending > 0 else None
            if batch is None:
                time.sleep(0.001)
                continue
            agent, m = sac.update(self.agent, jax.tree.map(jnp.asarray, batch))
            jax.block_until_ready(agent.step)
            with self.tr._lock:
                self.agent = agent
                self.done += 1
                self.metrics.append(jax.tree.map(np.asarray, m))

    def end_episode(self):
        """Let the learner catch up with the episode's updates (between episodes), return its agent."""
        while True:
            with self.tr._lock:
                if self.done >= self.target:
                    self.st.updates = self.done
                    return self.agent, list(self.metrics)
            time.sleep(0.001)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=10)


# ------------------------------------------------------------------------------------------------
# Derived statistics
# ------------------------------------------------------------------------------------------------


def trajectories_to_factor(sum_errors, baseline_sum_error: float, factor: float = 2.0, window: int = 10) -> Optional[int]:
    """The first training episode count k after which the moving mean (window `window`, over
    episodes 1..k, partial windows at the start) of the per-episode Σ error stays below
    baseline / factor for the rest of the run; None if it never does."""
    x = np.asarray(sum_errors, np.float64)
    if x.size == 0:
        return None
    c = np.cumsum(np.insert(x, 0, 0.0))
    k = np.arange(1, x.size + 1)
    lo = np.maximum(0, k - window)
    mm = (c[k] - c[lo]) / (k - lo)
    ok = mm < baseline_sum_error / factor
    if not ok[-1]:
        return None
    bad = np.nonzero(~ok)[0]
    return int(bad[-1] + 2) if bad.size else 1


# ------------------------------------------------------------------------------------------------
# The learned coarse simulator as a robot (paper-protocol informed initialisation)
# ------------------------------------------------------------------------------------------------


class LearnedRobot:
    """The neural coarse simulator behind the robot interface, so the online loop runs the
    paper's informed initialisation protocol on it (one episode per trajectory, replay ratio 1).
    Same reset (settle at [q_r(0), 0] for `settle_steps`), same safety abort (path tolerance,
    limits, non-finite) as `envs.learned_env.LearnedEnv`."""

    def __init__(self, model, settle_steps: int = 6, path_tolerance: float = 0.35, limit_margin: float = 0.02):
        self.model = model
        self.settle_steps = settle_steps
        self.path_tolerance, self.limit_margin = path_tolerance, limit_margin
        self._pred = jax.jit(model.predict)
        self._p = None
        self._stopped = True
        self._t = 0.0

    def reset(self, q0):
        from srcp_jax.real_robot import Reading

        q0 = np.asarray(q0, np.float64)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"reset expects 7 finite joint positions, got {q0}")
        p = np.concatenate([q0, np.zeros(7)]).astype(np.float32)
        hold = p.copy()
        for _ in range(self.settle_steps):
            p = np.asarray(self._pred(jnp.asarray(p), jnp.asarray(hold)))
        self._p, self._stopped, self._t = p, False, 0.0
        return Reading(p[:7].astype(np.float64), p[7:].astype(np.float64), t=0.0)

    def step(self, q_f, qd_f):
        from srcp_jax.real_robot import Reading

        if self._stopped:
            raise RuntimeError("learned robot is stopped; call reset() first")
        q_f = np.clip(np.asarray(q_f, np.float64), bf.Q_LOWER, bf.Q_UPPER)
        qd_f = np.clip(np.asarray(qd_f, np.float64), -bf.QD_LIMIT, bf.QD_LIMIT)
        f = np.concatenate([q_f, qd_f]).astype(np.float32)
        p = np.asarray(self._pred(jnp.asarray(self._p), jnp.asarray(f)))
        self._t += 0.05
        q, qd = p[:7].astype(np.float64), p[7:].astype(np.float64)
        if not np.all(np.isfinite(p)):
            self._stopped = True
            return Reading(self._p[:7].astype(np.float64), self._p[7:].astype(np.float64), True, "prediction diverged", self._t)
        self._p = p
        if np.any(np.abs(q - q_f) > self.path_tolerance):
            self._stopped = True
            return Reading(q, qd, True, "path tolerance", self._t)
        if np.any((q < bf.Q_LOWER - self.limit_margin) | (q > bf.Q_UPPER + self.limit_margin)):
            self._stopped = True
            return Reading(q, qd, True, "joint limit", self._t)
        return Reading(q, qd, t=self._t)

    def safe_stop(self):
        self._stopped = True


class SafeSimRobot:
    """A simulator with the robot interface (`reset`, `step` -> Reading) behind the real robot's
    safety layer: path-tolerance and joint-limit aborts on the simulated link state, `safe_stop`.
    Used for the physics-fitted coarse simulator (`physics_fit.PhysicsSim`) as a pretraining robot."""

    def __init__(self, sim, path_tolerance: float = 0.35, limit_margin: float = 0.02):
        self.sim = sim
        self.path_tolerance, self.limit_margin = path_tolerance, limit_margin
        self._stopped = True

    def reset(self, q0):
        rd = self.sim.reset(q0)
        self._stopped = False
        return rd

    def step(self, q_f, qd_f):
        from srcp_jax.real_robot import Reading

        if self._stopped:
            raise RuntimeError("simulated robot is stopped; call reset() first")
        q_c = np.clip(np.asarray(q_f, np.float64), bf.Q_LOWER, bf.Q_UPPER)
        rd = self.sim.step(q_f, qd_f)
        if rd.aborted:
            self._stopped = True
            return rd
        err = np.abs(rd.q - q_c)
        if np.any(err > self.path_tolerance):
            self._stopped = True
            return Reading(rd.q, rd.qd, True, f"path tolerance: error {err.max():.3f} rad", rd.t)
        if np.any((rd.q < bf.Q_LOWER - self.limit_margin) | (rd.q > bf.Q_UPPER + self.limit_margin)):
            self._stopped = True
            return Reading(rd.q, rd.qd, True, "joint limit", rd.t)
        return rd

    def safe_stop(self):
        self._stopped = True
