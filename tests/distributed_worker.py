"""Subprocess worker for tests/test_distributed.py (and a CPU demo of data-parallel pretraining).

JAX fixes its device count at import, so the simulated-device runs need their own process:

    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \
        python tests/distributed_worker.py --mode sharded --devices 4 --out /tmp/dp4.npz

Modes: `single` (the default single-device Pretrainer), `sharded` (ShardedPretrainer over
--devices local devices), `multihost` (jax.distributed.initialize on --coordinator with
--num-processes / --process-id, then ShardedPretrainer over every process's devices).
The env is the learned-dynamics env with a small deterministic network (the test checks equality
of the training programs, not what they learn) and 4 short min-jerk references. Writes an npz
of the final actor / critic parameters (flattened), the last chunk's metrics and the eval.
"""

from __future__ import annotations

import argparse


def build_env():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from srcp_jax import baxter_facts as bf
    from srcp_jax import coarse_sim as cs
    from srcp_jax.envs.learned_env import LearnedEnv

    cfg = cs.CoarseSimConfig(hidden=(32, 16))
    net = cs.MLP(cfg.hidden, cfg.activation)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 28)))
    # Δ-model whose output moves p_o towards the command: y_mean = 0, small y_std (bounded drift)
    norm = cs.Normalizer(x_mean=jnp.zeros(28), x_std=jnp.ones(28), y_mean=jnp.zeros(14),
                         y_std=jnp.full((14,), 2e-3))
    model = cs.CoarseSim(params=params, norm=norm, config=cfg)
    n, L = 4, 30
    q0 = np.asarray(bf.NEUTRAL_Q, float)
    tau = np.linspace(0.0, 1.0, L)[:, None]
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / ((L - 1) * 0.05)
    amp = np.array([0.05, -0.08, 0.1, 0.06])
    d = np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0])
    q = np.stack([q0 + a * s * d for a in amp])
    qd = np.stack([a * ds * d for a in amp])
    return LearnedEnv(model, q, qd, np.full(n, L))


def pcfg(num_envs: int, batch: int):
    from srcp_jax.training import PretrainConfig

    return PretrainConfig(num_envs=num_envs, num_seeds=1, total_env_steps=num_envs * 40, updates_per_iteration=2,
                          batch_size=batch, learning_starts=num_envs * 6, replay_capacity=num_envs * 40,
                          eval_every=num_envs * 40, eval_episodes=2, chunk_iterations=20, seed=0)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("single", "sharded", "multihost"), required=True)
    ap.add_argument("--devices", type=int, default=0)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--coordinator", default=None)
    ap.add_argument("--num-processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--hlo", action="store_true", help="also record the compiled chunk's largest all-gather")
    a = ap.parse_args(argv)

    if a.mode == "multihost":
        from srcp_jax.training import distributed as dist

        dist.initialize(a.coordinator, a.num_processes, a.process_id)
    import jax
    import numpy as np

    from srcp_jax.agents import SACConfig
    from srcp_jax.training import Pretrainer, train
    from srcp_jax.training import distributed as dist

    env = build_env()
    cfg = pcfg(a.num_envs, a.batch)
    if a.mode == "single":
        trainer = Pretrainer(env, SACConfig(), cfg, env)
    else:
        trainer = dist.ShardedPretrainer(env, SACConfig(), cfg, env, mesh=dist.make_mesh(a.devices or None))
    res = train(trainer)
    agent = dist.gather_to_host(res.state.agent)
    flat = {}
    for name in ("actor_params", "critic_params"):
        leaves = jax.tree.leaves(getattr(agent, name))
        flat[name] = np.concatenate([np.asarray(x, np.float64).ravel() for x in leaves])
    metrics = {f"m:{k}": np.asarray(v, np.float64) for k, v in res.last_train_metrics.items()}
    evals = {f"e:{k}": np.asarray(v, np.float64) for k, v in res.evals[-1][1].items()}
    info = {"devices": np.asarray(jax.device_count()), "processes": np.asarray(jax.process_count()),
            "replay_size": np.asarray(dist.gather_to_host(res.state.replay.size))}
    if a.hlo and a.mode != "single":
        import re

        txt = trainer._chunk_jit.lower(trainer.init()).compile().as_text()
        sizes = [int(np.prod([int(d) for d in m.group(1).split(",") if d])) for m in
                 re.finditer(r"= f32\[([0-9,]*)\][^ ]* all-gather\(", txt)]
        info["max_all_gather_elems"] = np.asarray(max(sizes, default=0))
        info["replay_obs_elems"] = np.asarray(int(np.prod(res.state.replay.data.obs.shape)))
    np.savez(a.out, **flat, **metrics, **evals, **info)
    print(f"ok mode={a.mode} devices={jax.device_count()} processes={jax.process_count()}")


if __name__ == "__main__":
    main()
