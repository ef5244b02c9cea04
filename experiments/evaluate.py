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

import numpy as np

from srcp_jax import controller as ctl  # noqa: E402
from srcp_jax import evaluation as ev  # noqa: E402
from srcp_jax import provenance  # noqa: E402
from srcp_jax import real_robot as rr  # noqa: E402
from srcp_jax import trajectories as tr  # noqa: E402

from srcp_jax.cli import non_negative_float, positive_int  # noqa: E402



def load_set(spec: str, n, cache_dir: str):
    if spec in ("train", "validation", "test"):
        return tr.standard_set(spec, n=n, cache_dir=cache_dir)
    if not os.path.exists(spec):
        raise SystemExit(f"error: trajectory set {spec!r} is neither train/validation/test nor an existing .npz file")
    try:
        return tr.load(spec)
    except (ValueError, OSError) as e:
        raise SystemExit(f"error: cannot load trajectory set {spec}: {e}") from None


def load_corrector(path: str, seed_index: int, inference: str = "mode"):
    """A factory of per-episode ReferenceCorrectors (policy mode) from a pretraining or online
    checkpoint. The corrector runs the MDP config stored WITH the checkpoint (state scaling,
    a_max, filter), so a policy never runs with another scaling than it learned with."""
    from srcp_jax import policy as policy_lib

    try:
        agent, mdp_cfg = policy_lib.load_agent_any(path, seed_index)
    except (OSError, ValueError, RuntimeError, IndexError, KeyError) as e:
        raise SystemExit(f"error: cannot load policy checkpoint {path}: {e}") from None
    return lambda: policy_lib.ReferenceCorrector(agent.actor_params, agent.cfg, mdp_cfg, deterministic=inference)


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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", choices=ctl.KINDS, default="id")
    ap.add_argument("--trajectories", default="test", help="train | validation | test | path/to/set.npz")
    ap.add_argument("--n", type=positive_int, default=None, help="use the first N trajectories")
    ap.add_argument("--payload", type=non_negative_float, nargs="+", default=[0.0, 0.9], help="kg, one run each")
    ap.add_argument("--hidden-seed", type=int, default=0)
    ap.add_argument("--out", default="results/baseline")
    ap.add_argument("--cache-dir", default="data/trajectories")
    ap.add_argument("--plot-index", type=int, default=0, help="trajectory to plot (Fig. 3)")
    ap.add_argument("--json-name", default="baseline_eval.json")
    ap.add_argument("--policy", default=None,
                    help="checkpoint directory of a trained agent: evaluate baseline + SRCP (policy mode)")
    ap.add_argument("--policy-seed-index", type=int, default=0, help="which seed of a multi-seed checkpoint")
    ap.add_argument("--inference", choices=("mode", "mean"), default="mode",
                    help="the policy's action at inference: the Beta mode (paper) or its mean (beyond the paper)")
    args = ap.parse_args(argv)

    trajs = load_set(args.trajectories, args.n, args.cache_dir)
    n = trajs.q.shape[0] if args.n is None else min(args.n, trajs.q.shape[0])
    if not 0 <= args.plot_index < n:
        ap.error(f"--plot-index {args.plot_index} outside 0..{n - 1}")
    cfg = ctl.ControllerConfig(kind=args.controller)
    os.makedirs(args.out, exist_ok=True)
    corrector_factory, label = None, args.controller
    if args.policy:
        corrector_factory = load_corrector(args.policy, args.policy_seed_index, args.inference)
        label = args.controller + "+SRCP" + ("" if args.inference == "mode" else "_mean")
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
