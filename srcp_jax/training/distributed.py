"""Data-parallel pretraining over all devices of one host, or of several hosts, with `jax.sharding`.

Design (no hand-written communication): the single-device `Pretrainer` program is jitted once
more with shardings over a 1-D `Mesh` of axis 'data' and XLA's SPMD partitioner inserts the
collectives.

* **Environments** are sharded on the env axis (every `env_state` / episode-accumulator leaf is
  (S, E, ...), split as P(None, 'data')): each device steps E / D envs; the stepping is
  elementwise in the env axis, so it needs no communication.
* **Replay** is sharded on the capacity axis (P(None, 'data')): each device holds capacity / D
  slots. The buffer stays ONE logical ring (the same layout as on one device), so a minibatch is
  a uniform sample over every transition of every device.
* **Gradients**: the minibatch is constrained to P('data') on its batch axis
  (`Pretrainer.batch_sharding` -> `sac.update_from_replay`), so each device computes the losses
  and gradients of B / D samples and XLA all-reduces the gradient sums: averaged across devices.
* **One agent**: actor, critics, targets, optimiser states, alpha and the rng are replicated;
  every device applies the same averaged update, so they stay identical.

Because it is the same program under a different partitioning (and JAX's threefry is
partitionable, `jax_threefry_partitionable`, so random draws do not depend on the sharding), a
sharded run equals the single-device run with the same global `num_envs` and `batch_size` up to
floating-point reduction order (tests/test_distributed.py). The single-device `Pretrainer` is the
default and is unchanged.

Multi-host: call `initialize(...)` (a thin wrapper of `jax.distributed.initialize`) in every
process before anything else touches JAX, then build the trainer with `make_mesh()` over
`jax.devices()` (all processes' devices). Every process runs the same script; the state is
created identically in each and each keeps only its addressable shards. Metrics and the agent
are replicated, so every process can read them; only process 0 should write files
(`is_main_process()`). `gather_to_host(state)` brings a sharded state to every process's host
memory (for a checkpoint written by process 0; it moves the whole replay, so checkpoint without
the replay on a cluster).

Weak scaling (the benchmark's setting): keep `num_envs / D` and `batch_size / D` fixed as D
grows. Requirements: `num_envs`, `replay_capacity` and `batch_size` divisible by the number of
devices (checked, with a clear error).
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from srcp_jax.training.pretrain import PretrainConfig, Pretrainer, PretrainState

DATA_AXIS = "data"


# ------------------------------------------------------------------------------------------------
# processes and meshes
# ------------------------------------------------------------------------------------------------


def initialize(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, local_device_ids: Optional[Sequence[int]] = None) -> None:
    """Join a multi-process JAX run (`jax.distributed.initialize`); call it first in every process.

    With no arguments on a cluster that JAX auto-detects (SLURM, Open MPI, TPU pods) the values come
    from the environment. On CPU-only processes the cross-process collectives use gloo."""
    # only selects the CPU backend's cross-process collectives: harmless on GPU hosts
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kw = {}
    if coordinator_address is not None:
        kw["coordinator_address"] = coordinator_address
    if num_processes is not None:
        kw["num_processes"] = int(num_processes)
    if process_id is not None:
        kw["process_id"] = int(process_id)
    if local_device_ids is not None:
        kw["local_device_ids"] = list(local_device_ids)
    jax.distributed.initialize(**kw)


def is_main_process() -> bool:
    return jax.process_index() == 0


def make_mesh(num_devices: Optional[int] = None) -> Mesh:
    """A 1-D mesh (axis 'data') over the first `num_devices` of `jax.devices()` (default: all of
    them, across all processes). A multi-process run must use every device."""
    devices = jax.devices()
    n = len(devices) if num_devices in (None, 0) else int(num_devices)
    if n < 1 or n > len(devices):
        raise ValueError(f"num_devices={num_devices}: this run has {len(devices)} device(s) "
                         f"({jax.process_count()} process(es))")
    if jax.process_count() > 1 and n != len(devices):
        raise ValueError(f"a multi-process run must use all {len(devices)} devices, got num_devices={n}")
    return Mesh(np.asarray(devices[:n]), (DATA_AXIS,))


def check_divisible(pcfg: PretrainConfig, num_devices: int) -> None:
    errs = [f"{name}={getattr(pcfg, name)} is not divisible by the {num_devices} devices"
            for name in ("num_envs", "replay_capacity", "batch_size") if getattr(pcfg, name) % num_devices]
    if errs:
        raise ValueError("data-parallel pretraining: " + "; ".join(errs))


# ------------------------------------------------------------------------------------------------
# shardings of the PretrainState
# ------------------------------------------------------------------------------------------------


def state_shardings(template: PretrainState, mesh: Mesh) -> PretrainState:
    """The NamedSharding of every leaf: agent, rng, seeds, counters replicated; env states and
    episode accumulators split on the env axis (dim 1); replay data split on the capacity axis
    (dim 1), its insert position and size replicated."""
    rep = NamedSharding(mesh, P())
    split = NamedSharding(mesh, P(None, DATA_AXIS))
    r = lambda t: jax.tree.map(lambda _: rep, t)  # noqa: E731
    s = lambda t: jax.tree.map(lambda _: split, t)  # noqa: E731
    replay = template.replay.replace(data=s(template.replay.data), insert_pos=r(template.replay.insert_pos),
                                     size=r(template.replay.size))
    return PretrainState(agent=r(template.agent), replay=replay, env_state=s(template.env_state),
                         episode=s(template.episode), rng=r(template.rng), seeds=r(template.seeds),
                         iteration=r(template.iteration))


def place(tree, shardings):
    """Host (or single-device) values -> global arrays with `shardings`; works with several
    processes (each passes the same values and keeps only its addressable shards)."""

    def one(x, sh):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])

    return jax.tree.map(one, tree, shardings)


def gather_to_host(tree):
    """Global arrays -> numpy on every process (an all-gather across processes when needed)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


# ------------------------------------------------------------------------------------------------
# the data-parallel trainer
# ------------------------------------------------------------------------------------------------


class ShardedPretrainer(Pretrainer):
    """`Pretrainer` whose `train_chunk` runs data-parallel over `mesh` (see the module docstring).

    Drop-in for `srcp_jax.training.train` and the checkpoint helpers: `init()` returns a sharded
    state, `train_chunk` keeps it sharded, `evaluate` runs on replicated actor params."""

    def __init__(self, env, sac_cfg=None, pcfg: PretrainConfig = PretrainConfig(), eval_env=None,
                 mesh: Optional[Mesh] = None):
        from srcp_jax.agents import sac

        super().__init__(env, sac.SACConfig() if sac_cfg is None else sac_cfg, pcfg, eval_env)
        self.mesh = make_mesh() if mesh is None else mesh
        self.num_devices = int(self.mesh.size)
        check_divisible(pcfg, self.num_devices)
        self.replicated = NamedSharding(self.mesh, P())
        self.batch_sharding = NamedSharding(self.mesh, P(DATA_AXIS))
        self.shardings = state_shardings(self.state_template(pcfg.num_seeds), self.mesh)
        self._chunk_jit = jax.jit(self._chunk, donate_argnums=0, in_shardings=(self.shardings,),
                                  out_shardings=(self.shardings, self.replicated))
        self._eval_jit = jax.jit(self._evaluate, in_shardings=(self.shardings.agent.actor_params, self.replicated),
                                 out_shardings=self.replicated)

    def empty_replay(self, num_seeds: int):
        """Zero replay created directly in its sharding (never materialised on one device)."""
        return jax.jit(lambda: Pretrainer.empty_replay(self, num_seeds), out_shardings=self.shardings.replay)()

    def init(self, seeds: Optional[Sequence[int]] = None) -> PretrainState:
        """`Pretrainer.init` (its replay already sharded), the rest placed in this trainer's shardings."""
        seeds = self.seeds() if seeds is None else [int(s) for s in seeds]
        if len(seeds) != self.pcfg.num_seeds:
            raise ValueError(f"the sharded trainer was built for num_seeds={self.pcfg.num_seeds}, got {len(seeds)} seeds")
        state = super().init(seeds)
        return self.shard(state.replace(replay=None)).replace(replay=state.replay)

    def shard(self, state: PretrainState) -> PretrainState:
        """A host / single-device state (e.g. restored from a checkpoint) -> this trainer's shardings
        (a state without replay, `replay=None`, stays without)."""
        shardings = self.shardings if state.replay is not None else self.shardings.replace(replay=None)
        return place(jax.device_get(state), shardings)
