"""Evaluate a controller on a trajectory set on the real robot: the paper's Tables I and II.

    python experiments/evaluate.py --controller id --trajectories test --payload 0 0.9 --out results/baseline

Prints Table I (per-joint mean ± SD of the average absolute joint-position error, 1e-2 rad, and
Σ) and Table II (average end-effector position error, cm), writes JSON (one entry per payload)
and plots one trajectory like the paper's Fig. 3.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from srcp_jax import controller as ctl  # noqa: E402
from srcp_jax import evaluation as ev  # noqa: E402
from srcp_jax import provenance  # noqa: E402
from srcp_jax import real_robot as rr  # noqa: E402
from srcp_jax import trajectories as tr  # noqa: E402

from srcp_jax.cli import HelpFormatter, non_negative_float, positive_int  # noqa: E402



def load_set(spec: str, n, cache_dir: str):
    if spec in ("train", "validation", "test"):
        return tr.standard_set(spec, n=n, cache_dir=cache_dir)
    if not os.path.exists(spec):
        raise SystemExit(f"error: trajectory set {spec!r} is neither train/validation/test nor an existing .npz file")
    try:
        return tr.load(spec)
    except (ValueError, OSError) as e:
        raise SystemExit(f"error: cannot load trajectory set {spec}: {e}") from None


def _load_step(step: Path, seed_index: int):
    """(agent, mdp_cfg) of one checkpoint step: an online-loop step (`ep_*`, state.json) or a
    pretraining step (`step_*`, meta.json); CheckpointError if it is damaged."""
    from srcp_jax.training import checkpoint as ck
    from srcp_jax.training import online

    if step.name.startswith("ep_") or (step / "state.json").is_file():
        with ck.step_as_directory(step) as d:
            st = online.load_checkpoint(d)
        return st.agent, st.mdp_cfg
    r = ck.restore(step)
    if not 0 <= seed_index < r.meta["num_seeds"]:
        raise IndexError(f"--policy-seed-index {seed_index}: checkpoint {r.path} has {r.meta['num_seeds']} seed(s)")
    return r.agent_for_seed(seed_index), r.mdp_cfg


def load_policy(path: str, seed_index: int = 0):
    """(agent, mdp_cfg, step) of a policy checkpoint: a checkpoint directory (its `latest` step,
    or, if that one is damaged, the newest intact older step: both the online loop and
    pretraining keep more than one), an online run directory (its ckpt/), or one step directory.
    Prints the step used and any damaged one skipped; SystemExit with a one-line error if none
    loads."""
    from srcp_jax.training import checkpoint as ck

    p = Path(path)
    one_line = lambda x: " ".join(str(x).split())  # noqa: E731
    if not p.exists():
        raise SystemExit(f"evaluate.py: error: --policy {path} does not exist")
    if not (p / "latest").is_file() and (p / "ckpt").is_dir():
        p = p / "ckpt"  # an online run directory
    skipped = []
    try:
        if (p / "meta.json").is_file() or (p / "state.json").is_file():  # one step, as asked
            (agent, mdp_cfg), step = _load_step(p, seed_index), p
        else:
            got = ck.load_newest_intact(p, lambda s: _load_step(s, seed_index))
            (agent, mdp_cfg), step, skipped = got.value, got.step, got.skipped
    except (ck.CheckpointError, OSError, ValueError, IndexError, KeyError) as e:
        raise SystemExit(f"evaluate.py: error: cannot load policy checkpoint {path}: {one_line(e)}") from None
    for s, why in skipped:
        print(f"--policy: checkpoint {s} is damaged ({one_line(why)}); skipped", flush=True)
    print(f"--policy: using checkpoint {step}{' (the previous intact one)' if skipped else ''}", flush=True)
    return agent, mdp_cfg, step


def load_corrector(path: str, seed_index: int, inference: str = "mode"):
    """A factory of per-episode ReferenceCorrectors (policy mode) from a pretraining or online
    checkpoint (see `load_policy`). The corrector runs the MDP config stored WITH the checkpoint
    (state scaling, a_max, filter), so a policy never runs with another scaling than it learned with."""
    from srcp_jax import policy as policy_lib

    agent, mdp_cfg, step = load_policy(path, seed_index)
    factory = lambda: policy_lib.ReferenceCorrector(agent.actor_params, agent.cfg, mdp_cfg, deterministic=inference)  # noqa: E731
    factory.step = str(step)
    return factory


def plot_fig3(log: ev.EpisodeLog, path: str, joint: int = 0, label: str = "baseline") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ee = ev.EEKinematics()
    n = log.n_reached
    t = np.arange(n) * 0.05
    p_ref, p_obs = ee(log.q_ref[:n]), ee(log.q_obs[:n])
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    ax[0, 0].plot(t, log.q_ref[:n, joint], "b:", label="reference")
    ax[0, 0].plot(t, log.q_obs[:n, joint], "r-", label=label)
    if not np.allclose(log.q_cmd[:n], log.q_ref[:n]):
        ax[0, 0].plot(t, log.q_cmd[:n, joint], "m--", label="corrected reference")
    ax[0, 0].set(xlabel="t [s]", ylabel=f"joint {joint + 1} position [rad]", title="a) joint position")
    ax[0, 0].legend()
    ax[0, 1].plot(t, (log.q_obs[:n, joint] - log.q_ref[:n, joint]) * 100, "r-")
    ax[0, 1].set(xlabel="t [s]", ylabel="error [1e-2 rad]", title="b) joint tracking error")
    ax[1, 0].plot(p_ref[:, 0], p_ref[:, 1], "b:", label="reference")
    ax[1, 0].plot(p_obs[:, 0], p_obs[:, 1], "r-", label=label)
    ax[1, 0].set(xlabel="x [m]", ylabel="y [m]", title="c) end-effector path (top view)")
    ax[1, 0].axis("equal")
    ax[1, 1].plot(t, np.linalg.norm(p_obs - p_ref, axis=1) * 100, "r-")
    ax[1, 1].set(xlabel="t [s]", ylabel="error [cm]", title="d) end-effector error")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--controller", choices=ctl.KINDS, default="id", help="the robot's low-level controller")
    ap.add_argument("--trajectories", default="test", help="train | validation | test | path/to/set.npz")
    ap.add_argument("--n", type=positive_int, default=None, help="use the first N trajectories (default: all)")
    ap.add_argument("--payload", type=non_negative_float, nargs="+", default=[0.0, 0.9], help="kg, one run each")
    ap.add_argument("--hidden-seed", type=int, default=0, help="which draw of the robot's hidden parameter mismatch")
    ap.add_argument("--out", default="results/baseline", help="directory for the JSON and the Fig. 3 plots")
    ap.add_argument("--cache-dir", default="data/trajectories", help="where generated trajectory sets are cached")
    ap.add_argument("--plot-index", type=int, default=0, help="trajectory to plot (Fig. 3)")
    ap.add_argument("--json-name", default="baseline_eval.json", help="file name of the JSON in --out")
    ap.add_argument("--policy", default=None,
                    help="checkpoint directory of a trained agent (or an online run directory): evaluate "
                         "baseline + SRCP (policy mode); a damaged newest checkpoint falls back to the previous "
                         "intact one, and the one used is printed (default: the baseline only)")
    ap.add_argument("--policy-seed-index", type=int, default=0, help="which seed of a multi-seed checkpoint")
    ap.add_argument("--inference", choices=("mode", "mean"), default="mode",
                    help="the policy's action at inference: the Beta mode (paper) or its mean (beyond the paper)")
    args = ap.parse_args(argv)

    corrector_factory, label = None, args.controller
    if args.policy:
        corrector_factory = load_corrector(args.policy, args.policy_seed_index, args.inference)
        label = args.controller + "+SRCP" + ("" if args.inference == "mode" else "_mean")
    trajs = load_set(args.trajectories, args.n, args.cache_dir)
    n = trajs.q.shape[0] if args.n is None else min(args.n, trajs.q.shape[0])
    if not 0 <= args.plot_index < n:
        ap.error(f"--plot-index {args.plot_index} outside 0..{n - 1}")
    cfg = ctl.ControllerConfig(kind=args.controller)
    os.makedirs(args.out, exist_ok=True)  # only once the inputs loaded: a failed command leaves no folder
    # with --policy the baseline (same controller, uncorrected reference) runs too, on the same robot
    # and trajectories, so the JSON and the tables hold both side by side
    variants = [(args.controller, None)] + ([(label, corrector_factory)] if args.policy else [])
    entries, cols = [], {}
    for payload in args.payload:
        for name, factory in variants:
            t0 = time.time()
            try:
                from tqdm import tqdm

                bar = tqdm(total=n, desc=f"{name} payload {payload} kg", leave=False)
                prog = lambda i, n_: bar.update(1)  # noqa: E731
            except ImportError:
                bar, prog = None, None
            summ, per, logs = ev.evaluate_set(
                lambda: rr.RealRobot(hidden_seed=args.hidden_seed, payload_kg=payload, controller=cfg),
                trajs, n=n, corrector_factory=factory,
                keep_logs=args.plot_index + 1, progress=prog)
            if bar:
                bar.close()
            wall = time.time() - t0
            summ.update({"payload_kg": payload, "hidden_seed": args.hidden_seed, "controller": name,
                         "policy_checkpoint": args.policy if factory else None,
                         "policy_checkpoint_step": factory.step if factory else None,
                         "inference": args.inference if factory else None,
                         "trajectory_set": args.trajectories, "wallclock_s": wall})
            entries.append(summ)
            cols[f"{name} {payload:g} kg"] = summ
            fig = os.path.join(args.out, f"fig3_{name.replace('+', '_')}_payload{payload:g}.png")
            plot_fig3(logs[args.plot_index], fig, label=name)
    config = {"controller": cfg.to_dict(), "trajectory_set": args.trajectories, "n": n,
              "trajectory_metadata": {k: v for k, v in trajs.metadata.items() if k in ("seed", "version", "n")}}
    out = {"entries": entries, **provenance.provenance(config, {"hidden_seed": args.hidden_seed,
                                                               "trajectory_seed": trajs.metadata.get("seed")})}
    path = os.path.join(args.out, args.json_name)
    provenance.write_json(path, out)
    print("\nTable I: average joint position tracking error, 1e-2 rad (mean ± SD over trajectories)")
    print(ev.format_table1(cols))
    print("\nTable II: average end-effector position tracking error, cm")
    print(ev.format_table2(cols))
    print(f"\nwrote {path}")
    return out


if __name__ == "__main__":
    main()
