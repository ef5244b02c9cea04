"""Merge the JSON files of one `benchmarks/env_throughput.py` run (e.g. the parts written by
`benchmarks/gpu_env_suite.sh` on the device) into `benchmarks/results/env_throughput.json`.

    python benchmarks/merge_throughput.py --run h100_session9 /path/to/a_full_lean.json /path/to/b_phys.json

The results file is a list of rows (the issue's format). Each merged row carries its run's name
(`run`), the part file it came from (`part`) and that part's provenance (git commit, packages,
device, seeds, config and its hash), so every row can be checked and rerun on its own. Refuses a
run name already present in any row, a part file name given twice, parts from different commits or
devices, parts that name no commit (or, without --allow-dirty, an uncommitted tree), files without
rows and a results file that is not a list, so nothing already committed is overwritten or
duplicated.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from srcp_jax import provenance  # noqa: E402


PROVENANCE = ("git_commit", "packages", "device", "seeds", "config_hash", "config")


def merge(target: list, run: str, parts: list[tuple[str, dict]], allow_dirty: bool = False) -> list:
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
    new = [{**{k: p.get(k) for k in PROVENANCE}, **r, "run": run, "part": os.path.basename(path)}
           for path, p in parts for r in p["rows"]]
    return list(target) + new


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="name of this run, e.g. h100_session9")
    ap.add_argument("--into", default="benchmarks/results/env_throughput.json")
    ap.add_argument("--allow-dirty", action="store_true", help="accept parts recorded from an uncommitted tree")
    ap.add_argument("parts", nargs="+")
    args = ap.parse_args(argv)
    parts = []
    for path in args.parts:
        try:
            with open(path) as f:
                parts.append((path, json.load(f)))
        except (OSError, json.JSONDecodeError) as e:
            sys.exit(f"error: cannot read {path}: {e}")
    with open(args.into) as f:
        target = json.load(f)
    try:
        out = merge(target, args.run, parts, allow_dirty=args.allow_dirty)
    except ValueError as e:
        sys.exit(f"error: {e}")
    provenance.write_json(args.into, out)
    new = out[len(target):]
    print(f"{len(new)} rows of run {args.run!r} merged into {args.into}")
    for r in new:
        v = "error" if "error" in r else f"{r['control_steps_per_s']:.3g} control steps/s, compile {r['compile_s']:.1f} s"
        print(f"| {r['workload']} | {r['backend']} | {r.get('physics_step', '')} | {r['num_envs']} | {v} |")


if __name__ == "__main__":
    main()
