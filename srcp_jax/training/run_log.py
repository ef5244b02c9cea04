"""Reading a run directory's per-episode logs (metrics.csv, evals.jsonl), as written by the online
loop's CLI. A resumed run may have re-run an episode whose row was written before the kill: the
last row of each episode wins."""

from __future__ import annotations

import csv
import json
import os


def _last_per_episode(rows) -> list[dict]:
    by_ep = {}
    for r in rows:
        by_ep[int(r["episode"])] = r
    return [by_ep[k] for k in sorted(by_ep)]


def read_metrics(run_dir) -> list[dict]:
    """metrics.csv rows (strings), one per episode, in episode order; [] when absent."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        return _last_per_episode(csv.DictReader(fh))


def read_evals(run_dir) -> list[dict]:
    """evals.jsonl records, one per evaluated episode, in episode order; [] when absent."""
    path = os.path.join(run_dir, "evals.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        return _last_per_episode(json.loads(line) for line in fh if line.strip())
