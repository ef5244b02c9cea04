"""Online fine-tuning of SRCP on the (CPU) real robot: the paper's Learning Process.

    # from random initialisation, 1000 training trajectories, fast (simulated) time:
    python experiments/online.py --init random --episodes 1000 --run-dir runs/online/random_s0
    # from an informed-initialisation (learned simulator) or MJX-pretrained checkpoint:
    python experiments/online.py --init checkpoint --init-checkpoint ckpt/informed --run-dir runs/online/ii_s0
    # real time (robot at wall-clock 20 Hz, learner thread):
    python experiments/online.py --init random --episodes 3 --timing realtime --run-dir runs/online/rt
    # resume a killed run (same command line + --resume):
    python experiments/online.py ... --run-dir runs/online/random_s0 --resume
    # paper-protocol informed initialisation: the same loop on the learned coarse simulator
    python experiments/online.py --robot learned --learned-model models/coarse_sim_h0_p0 --episodes 300 \\
        --run-dir runs/informed_paper_s0

Training trajectories: standard_set('train', run=--train-run) in a seed-dependent order;
evaluation every --eval-every episodes: the policy's MODE on the first --eval-trajectories of the
validation set (never the test set). The robot is `RealRobot(hidden_seed=--hidden-seed,
payload_kg=--payload)`; the loop only sends corrected reference points and reads encoders.

--override key=value sets an OnlineConfig ('online.' prefix), SACConfig ('sac.') or MDPConfig
('mdp.', fresh runs from random init only; a checkpoint's MDP is kept) field; without a prefix
the first config that has the field. --faults key=value sets a real_robot.Faults field.

Outputs in --run-dir: metrics.csv (one row per training episode), evals.jsonl, summary.json
(provenance, configs, final evaluation, time to 2x, real-time factor, latency, alpha),
episodes/ (every episode's transitions and log), ckpt/ (latest agent; `experiments/evaluate.py
--policy <run-dir>/ckpt` evaluates it on the test set).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time

_T0 = time.perf_counter()

import numpy as np  # noqa: E402

from srcp_jax import mdp, provenance  # noqa: E402
from srcp_jax import trajectories as trj  # noqa: E402
from srcp_jax.agents import sac  # noqa: E402
from srcp_jax.real_robot import Faults, RealRobot  # noqa: E402
from srcp_jax.training import online  # noqa: E402

from srcp_jax.cli import apply_overrides as cli_apply_overrides  # noqa: E402

BASELINE_JSON = "results/baseline_error_stats.json"


def apply_overrides(pairs, cfgs: dict):
    """cfgs: prefix -> dataclass instance; returns the updated dict (cli_types.apply_overrides)."""
    return cli_apply_overrides(pairs, cfgs)[0]


def parse_faults(items) -> Faults:
    f = Faults()
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--faults expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        if not hasattr(f, k):
            raise ValueError(f"--faults: unknown field {k!r} (fields: {[x.name for x in dataclasses.fields(Faults)]})")
        f = dataclasses.replace(f, **{k: type(getattr(f, k))(v)})
    return f


def baseline_sum_error(path: str = BASELINE_JSON):
    """The baseline's mean Σ joint error (1e-2 rad) on TRAINING trajectories (for time-to-2x)."""
    try:
        with open(path) as fh:
            d = json.load(fh)
        return float(d["train_summary"]["sum_error_1e-2rad"])
    except (OSError, KeyError, ValueError):
        return None


class CSVLog:
    def __init__(self, run_dir):
        self.path = os.path.join(run_dir, "metrics.csv")
        self.fields = None
        self.evals = open(os.path.join(run_dir, "evals.jsonl"), "a")

    def __call__(self, kind, episode, m):
        flat = {k: v for k, v in m.items() if not isinstance(v, (list, dict))}
        if kind == "eval":
            self.evals.write(json.dumps({"episode": episode, **m}, default=float) + "\n")
            self.evals.flush()
            return
        new = not os.path.exists(self.path)
        if self.fields is None:
            if not new:
                with open(self.path) as fh:
                    self.fields = next(csv.reader(fh))
            else:
                self.fields = list(flat)
        with open(self.path, "a", newline="") as fh:
            w = csv.DictWriter(fh, self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(flat)

    def close(self):
        self.evals.close()


def read_metrics(run_dir) -> list[dict]:
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    # a resumed run may have re-run an episode whose row was written before the kill: keep the last
    by_ep = {}
    for r in rows:
        by_ep[int(r["episode"])] = r
    return [by_ep[k] for k in sorted(by_ep)]


def read_evals(run_dir) -> list[dict]:
    path = os.path.join(run_dir, "evals.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        recs = [json.loads(line) for line in fh if line.strip()]
    by_ep = {}
    for r in recs:
        by_ep[int(r["episode"])] = r
    return [by_ep[k] for k in sorted(by_ep)]


def build_parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", choices=("random", "checkpoint"), default="random")
    ap.add_argument("--init-checkpoint", default=None, help="pretraining or online checkpoint directory")
    ap.add_argument("--init-seed-index", type=int, default=0, help="which seed of a multi-seed pretraining checkpoint")
    ap.add_argument("--keep-optimizer", action="store_true", help="carry the pretrained Adam states")
    ap.add_argument("--keep-lr-phase", action="store_true", help="continue the pretrained LR phase / update counter")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robot", choices=("real", "learned", "physics"), default="real",
                    help="real: the CPU real robot; learned: the neural coarse simulator; physics: the "
                         "physics-fitted coarse simulator (both as pretraining robots)")
    ap.add_argument("--learned-model", default=None, help="--robot learned: coarse-simulator directory")
    ap.add_argument("--physics-fit", default=None, help="--robot physics: experiments/fit_physics.py output")
    ap.add_argument("--hidden-seed", type=int, default=0)
    ap.add_argument("--payload", type=float, default=0.0)
    ap.add_argument("--faults", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-robot-noise", action="store_true",
                    help="switch the robot's encoder noise off (deterministic runs, e.g. the resume test)")
    ap.add_argument("--timing", choices=online.TIMINGS, default="fast")
    ap.add_argument("--eval-every", type=int, default=None)
    ap.add_argument("--eval-trajectories", type=int, default=None)
    ap.add_argument("--train-trajectories", type=int, default=1000)
    ap.add_argument("--max-train-length", type=int, default=None,
                    help="use only training trajectories of at most this many points (smoke tests)")
    ap.add_argument("--train-run", type=int, default=0)
    ap.add_argument("--cache-dir", default="data/trajectories")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--time-limit-s", type=float, default=None)
    ap.add_argument("--baseline-sum-error", type=float, default=None,
                    help="baseline mean Σ error (1e-2 rad) for time-to-2x; default: training-set value in " + BASELINE_JSON)
    ap.add_argument("--no-tqdm", action="store_true")
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.episodes <= 0:
        ap.error(f"--episodes must be positive, got {args.episodes}")
    if not np.isfinite(args.payload) or args.payload < 0:
        ap.error(f"--payload must be a finite mass >= 0 kg, got {args.payload}")
    if args.init == "checkpoint" and not args.init_checkpoint:
        ap.error("--init checkpoint needs --init-checkpoint PATH")
    if args.robot == "learned" and not args.learned_model:
        ap.error("--robot learned needs --learned-model PATH")
    if args.robot == "physics" and not args.physics_fit:
        ap.error("--robot physics needs --physics-fit PATH")
    if args.train_trajectories <= 0:
        ap.error("--train-trajectories must be positive")
    try:
        faults = parse_faults(args.faults)
    except ValueError as e:
        ap.error(str(e))

    ocfg = online.OnlineConfig(episodes=args.episodes, seed=args.seed, timing=args.timing)
    if args.eval_every is not None:
        ocfg = dataclasses.replace(ocfg, eval_every=args.eval_every)
    if args.eval_trajectories is not None:
        ocfg = dataclasses.replace(ocfg, eval_trajectories=args.eval_trajectories)
    try:
        cfgs = apply_overrides(args.override, {"online": ocfg, "sac": sac.SACConfig(), "mdp": mdp.MDPConfig()})
    except ValueError as e:
        ap.error(str(e))
    ocfg, sac_cfg, mdp_cfg = cfgs["online"], cfgs["sac"], cfgs["mdp"]
    if not any(o.split("=", 1)[0].strip() in ("sac.action_size", "action_size") for o in args.override):
        sac_cfg = dataclasses.replace(sac_cfg, action_size=mdp.action_dim(mdp_cfg))  # 7 without velocity corrections

    os.makedirs(args.run_dir, exist_ok=True)
    train_set = trj.standard_set("train", n=args.train_trajectories, cache_dir=args.cache_dir, run=args.train_run)
    eval_set = trj.standard_set("validation", n=max(ocfg.eval_trajectories, 1), cache_dir=args.cache_dir)
    if args.max_train_length is not None:
        keep = np.nonzero(np.asarray(train_set.lengths) <= args.max_train_length)[0]
        if keep.size == 0:
            ap.error(f"--max-train-length {args.max_train_length}: no training trajectory is that short")
        train_set = train_set.subset(keep)

    if args.robot == "real":
        robot = RealRobot(hidden_seed=args.hidden_seed, payload_kg=args.payload, faults=faults, seed=args.seed,
                          noise=not args.no_robot_noise)
        robot_info = {"kind": "real", "hidden_seed": args.hidden_seed, "payload_kg": args.payload,
                      "faults": dataclasses.asdict(faults)}
    elif args.robot == "physics":
        from srcp_jax import physics_fit as pf

        try:
            fit = pf.load_fit(args.physics_fit)
        except (OSError, ValueError, KeyError) as e:
            ap.error(f"--physics-fit {args.physics_fit}: {e}")
        robot = online.SafeSimRobot(pf.PhysicsSim(fit.arm_params, fit.latency_steps))
        robot_info = {"kind": "physics", "fit": args.physics_fit, "latency_steps": int(fit.latency_steps)}
    else:
        from srcp_jax import coarse_sim as cs

        robot = online.LearnedRobot(cs.load(args.learned_model))
        robot_info = {"kind": "learned", "model": args.learned_model}

    agent, info = None, {"init": args.init}
    resuming = args.resume and os.path.isfile(os.path.join(args.run_dir, "ckpt", "latest"))
    if not resuming and args.init == "checkpoint":
        try:
            agent, ck_mdp, info = online.init_agent("checkpoint", sac_cfg, args.seed, args.init_checkpoint,
                                                    args.init_seed_index, args.keep_optimizer, args.keep_lr_phase)
        except Exception as e:
            raise SystemExit(f"error: cannot load --init-checkpoint {args.init_checkpoint}: {e}") from None
        if any(o.startswith("mdp.") for o in args.override):
            ap.error("mdp.* overrides are not allowed with --init checkpoint: the checkpoint's MDP config is used")
        mdp_cfg = ck_mdp
    info.update(robot=robot_info, train_trajectories=args.train_trajectories, train_run=args.train_run)
    try:
        trainer = online.OnlineTrainer(robot, train_set, eval_set, args.run_dir, agent=agent, sac_cfg=sac_cfg,
                                       mdp_cfg=mdp_cfg, ocfg=ocfg, info=info, resume=args.resume)
    except FileExistsError as e:
        raise SystemExit(f"error: {e}") from None
    st = trainer.state
    print(f"online: {args.robot} robot, init {info.get('init')}, {'resumed at episode ' + str(st.episode) if trainer.resumed else 'fresh'}; "
          f"{ocfg.episodes} episodes, utd {ocfg.utd}, batch {st.sac_cfg.batch_size}, lr period {st.sac_cfg.lr_period_updates} "
          f"updates, timing {ocfg.timing}; run dir {args.run_dir}", flush=True)

    log = CSVLog(args.run_dir)
    bar = None
    if not args.no_tqdm:
        try:
            from tqdm import tqdm

            bar = tqdm(total=ocfg.episodes, initial=st.episode, unit="traj", dynamic_ncols=True)
        except ImportError:
            pass

    def progress(kind, episode, m):
        log(kind, episode, m)
        if kind == "eval":
            msg = (f"[eval @ {episode} traj] Σ {m['sum_error_1e-2rad']:.2f}e-2 rad, EE {m['ee_error_cm']:.2f} cm, "
                   f"aborts {m['aborts']}, at-bound {m.get('fraction_at_bound', float('nan')):.3f}")
            if bar is None:
                print(msg, flush=True)
            else:
                bar.write(msg)
        elif bar is not None:
            bar.update(1)
            bar.set_postfix(err=f"{m['sum_error_1e-2rad']:.2f}", r=f"{m['reward_mean']:.3f}", alpha=f"{m['alpha']:.3f}")
        elif episode % 10 == 0:
            print(f"episode {episode}: Σ {m['sum_error_1e-2rad']:.2f}, reward {m['reward_mean']:.3f}, "
                  f"alpha {m['alpha']:.3f}, wall {m['wall_s']:.0f} s", flush=True)

    t_train = time.perf_counter()
    st = trainer.train(progress_fn=progress, time_limit_s=args.time_limit_s)
    train_wall = time.perf_counter() - t_train
    if bar is not None:
        bar.close()
    log.close()

    rows = read_metrics(args.run_dir)
    errs = [float(r["sum_error_1e-2rad"]) for r in rows]
    base = args.baseline_sum_error if args.baseline_sum_error is not None else baseline_sum_error()
    lat = [float(r["latency_ms_mean"]) for r in rows if r.get("latency_ms_mean") not in (None, "", "nan")]
    evals = read_evals(args.run_dir)
    to2 = online.trajectories_to_factor(errs, base, 2.0) if base else None
    ep_robot_s = st.robot_time_s / max(st.episode, 1)
    summary = {
        "run_dir": args.run_dir, "episodes": st.episode, "transitions": st.transitions, "updates": st.updates,
        "robot_time_s": st.robot_time_s, "eval_robot_time_s": st.eval_robot_time_s,
        "wallclock_s": st.wall_s, "wallclock_this_invocation_s": time.perf_counter() - _T0,
        "real_time_factor": st.robot_time_s / st.wall_s if st.wall_s > 0 else None,
        "baseline_train_sum_error_1e-2rad": base, "trajectories_to_2x": to2,
        "robot_minutes_to_2x": (to2 * ep_robot_s / 60.0) if to2 else None,
        "final_alpha": float(st.agent.alpha), "inference_latency_ms_mean": float(np.mean(lat)) if lat else None,
        "missed_deadlines": int(sum(int(r.get("missed_deadlines", 0) or 0) for r in rows)),
        "aborts": int(sum(r.get("aborted") == "True" for r in rows)),
        "final_eval": evals[-1] if evals else None,
        "learning_curve": [{"episode": int(r["episode"]) + 1, "sum_error_1e-2rad": float(r["sum_error_1e-2rad"]),
                            "reward_mean": float(r["reward_mean"]), "vel_error_sum": float(r["vel_error_sum"])}
                           for r in rows],
        "evals": evals, "info": st.info,
        **provenance.provenance({"online": st.ocfg.to_dict(), "sac": st.sac_cfg.to_dict(), "mdp": st.mdp_cfg.to_dict(),
                                 "args": vars(args)}, {"seed": args.seed, "hidden_seed": args.hidden_seed}),
    }
    provenance.write_json(os.path.join(args.run_dir, "summary.json"), summary)
    rtf = summary["real_time_factor"]
    print(f"{st.episode} episodes, {st.transitions} transitions, {st.updates} updates; robot {st.robot_time_s / 60:.1f} min "
          f"in {st.wall_s / 60:.1f} min wall ({rtf:.1f}x real time; this call's loop {train_wall:.0f} s); "
          f"to 2x baseline: {to2} trajectories; final alpha {st.agent.alpha:.3f}; wrote {args.run_dir}/summary.json")


if __name__ == "__main__":
    main()
