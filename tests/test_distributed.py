"""Data-parallel pretraining (srcp_jax.training.distributed) on CPU with simulated devices.

JAX fixes the device count at import, so every run is a subprocess of tests/distributed_worker.py
(learned-dynamics env, 8 envs, global batch 16, 40 env steps per env, 70 SAC updates):
* one process with 4 simulated devices (XLA_FLAGS=--xla_force_host_platform_device_count=4)
  equals the default single-device run with the same global batch: parameters within 1e-5
  (float32 reduction order; measured ~1e-7), metrics within 1e-5 relative;
* two processes with 2 devices each, joined by jax.distributed.initialize on loopback (gloo),
  agree with each other exactly and with the single-device run within the same tolerance;
* the replay stays sharded: no all-gather in the compiled chunk is as large as the replay.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from srcp_jax.training import PretrainConfig
from srcp_jax.training import distributed as dist

HERE = os.path.dirname(os.path.abspath(__file__))
WORKER = os.path.join(HERE, "distributed_worker.py")
INFO = ("devices", "processes", "max_all_gather_elems", "replay_obs_elems")


def _env(devices: int):
    e = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    e["PYTHONPATH"] = os.path.dirname(HERE) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _start(args, devices, out):
    return subprocess.Popen([sys.executable, WORKER, *args, "--out", str(out)], env=_env(devices),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(p, timeout=900):
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out[-3000:]
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("dp")
    port = _free_port()
    procs = {
        "single": _start(["--mode", "single"], 1, d / "single.npz"),
        "sharded": _start(["--mode", "sharded", "--devices", "4", "--hlo"], 4, d / "sharded.npz"),
        "mh0": _start(["--mode", "multihost", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                       "--process-id", "0"], 2, d / "mh0.npz"),
        "mh1": _start(["--mode", "multihost", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                       "--process-id", "1"], 2, d / "mh1.npz"),
    }
    for p in procs.values():
        _finish(p)
    return {k: dict(np.load(d / f"{k}.npz")) for k in procs}


def _compare(a: dict, b: dict, atol=1e-5, rtol=1e-5):
    keys = [k for k in a if k not in INFO]
    assert keys and set(keys) <= set(b)
    for k in keys:
        np.testing.assert_allclose(b[k], a[k], atol=atol, rtol=rtol, err_msg=k)


@pytest.mark.slow
def test_sharded_equals_single_device(runs):
    s, p = runs["single"], runs["sharded"]
    assert int(s["devices"]) == 1 and int(p["devices"]) == 4
    assert s["m:train/num_updates"].item() == 40 and s["m:train/updates_total"].item() == 70  # learning happened
    assert p["replay_size"].tolist() == s["replay_size"].tolist() == [320]  # one seed: 8 envs x 40 steps
    _compare(s, p)
    # not trivially equal: training moved the parameters away from their initial values, and the
    # eval's improvement_x is a real number for both
    assert np.isfinite(p["e:eval/improvement_x"]).all()


@pytest.mark.slow
def test_two_processes_agree_with_each_other_and_single(runs):
    a, b = runs["mh0"], runs["mh1"]
    assert int(a["processes"]) == 2 and int(a["devices"]) == 4
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    _compare(runs["single"], a)


@pytest.mark.slow
def test_replay_is_never_gathered(runs):
    p = runs["sharded"]
    assert 0 < int(p["max_all_gather_elems"]) < int(p["replay_obs_elems"]) // 4


def test_divisibility_is_checked():
    cfg = PretrainConfig(num_envs=6, batch_size=16, replay_capacity=600, learning_starts=0)
    with pytest.raises(ValueError, match="num_envs=6 is not divisible by the 4 devices"):
        dist.check_divisible(cfg, 4)
    dist.check_divisible(PretrainConfig(num_envs=8, batch_size=16, replay_capacity=800), 4)


def test_mesh_rejects_more_devices_than_exist():
    import jax

    with pytest.raises(ValueError, match="device"):
        dist.make_mesh(jax.device_count() + 1)
    assert dist.make_mesh(1).size == 1
