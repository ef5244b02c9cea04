"""Provenance recorded in every results JSON: git commit, package versions, device, seeds, config hash."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import threading
from importlib import metadata
from pathlib import Path

import numpy as np


def git_commit(root: str | None = None) -> str:
    """HEAD (+ '-dirty'), or the commit named by $SRCP_GIT_COMMIT where one is set (marked as
    such), else 'unknown'. The variable wins over git: a copy of the tree on a device machine may
    carry stale git metadata (the H100 rows of cd956bb in benchmarks/results/env_throughput.json: the
    copy's .git was at c07871a, so cd956bb's tree read as c07871a + '-dirty')."""
    root = root or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    told = os.environ.get("SRCP_GIT_COMMIT")
    if told:
        return f"{told} (from SRCP_GIT_COMMIT)"
    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if res.returncode != 0:
            return "unknown"
        sha = res.stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (sha or "unknown") + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for p in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy", "chex", "orbax-checkpoint"):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def device_string() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    desc = f"cpu: {cpu} x{os.cpu_count()}"
    try:
        import jax

        devs = jax.devices()
        if devs and devs[0].platform != "cpu":
            desc = f"{devs[0].platform}: {devs[0].device_kind} x{len(devs)}; " + desc
    except Exception:  # jax missing or no backend: the CPU string is still right
        pass
    return desc


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:12]


def provenance(config: dict, seeds) -> dict:
    return {
        "git_commit": git_commit(),
        "packages": package_versions(),
        "device": device_string(),
        "seeds": seeds,
        "config_hash": config_hash(config),
        "config": config,
    }


def temp_path(path) -> Path:
    """A hidden temporary name next to `path`, unique to this process and thread, ending in the
    same suffix (np.savez appends .npz otherwise): write there, then `os.replace` it onto `path`. An
    interrupted write never clobbers the old file, and two writers of the same file (two
    experiments filling one cache entry) never collide on the temporary."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.{threading.get_ident()}.tmp{p.suffix}")


def write_json(path: str, payload: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = temp_path(path)
    with open(tmp, "w") as fh:
        json.dump(payload, fh, indent=2, default=_default)
    os.replace(tmp, path)  # atomic: an interrupted write never clobbers an earlier result


def write_npz(path, compressed: bool = False, **arrays) -> None:
    """`arrays` written to `path` (np.savez, or np.savez_compressed) whole or not at all."""
    tmp = temp_path(path)
    (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
    os.replace(tmp, path)


def _default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


# Results files that collect rows of several runs

MERGED_PROVENANCE = ("git_commit", "packages", "device", "seeds", "config_hash", "config")


def merge_result_rows(target: list, run: str, parts: list[tuple[str, dict]], allow_dirty: bool = False) -> list:
    """`target` (a results file: a list of rows) with the rows of `parts` [(path, result)] appended,
    each row carrying its part's provenance (MERGED_PROVENANCE), the run name and the part file's
    name (benchmarks/merge_throughput.py). ValueError if the run name is taken, the parts disagree
    on commit or device, name no commit, or come from an uncommitted tree (unless allow_dirty)."""
    if not isinstance(target, list) or not all(isinstance(r, dict) for r in target):
        raise ValueError("the results file is not a list of rows")
    if any(r.get("run") == run for r in target):
        raise ValueError(f"run {run!r} is already in the results; pick a new name")
    if not parts:
        raise ValueError("no part files given")
    names = [os.path.basename(path) for path, _ in parts]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"part file names given more than once: {dup}")
    for path, p in parts:
        if not isinstance(p, dict) or not isinstance(p.get("rows"), list) or not p["rows"]:
            raise ValueError(f"{path}: no rows (not an env_throughput.py result?)")
    for key in ("git_commit", "device"):
        seen = {p.get(key) for _, p in parts}
        if len(seen) != 1:
            raise ValueError(f"parts disagree on {key}: {sorted(map(str, seen))}")
    commit = str(parts[0][1].get("git_commit"))
    if commit in ("None", "unknown", "HEAD", ""):
        raise ValueError(f"the parts name no commit (git_commit = {commit!r}): set SRCP_GIT_COMMIT on the device")
    if commit.endswith("-dirty") and not allow_dirty:
        raise ValueError(f"the parts come from an uncommitted tree ({commit}); pass --allow-dirty to merge anyway")
    new = [{**{k: p.get(k) for k in MERGED_PROVENANCE}, **r, "run": run, "part": os.path.basename(path)}
           for path, p in parts for r in p["rows"]]
    return list(target) + new
