#!/usr/bin/env bash
# One GPU command on a machine without network (carry .whl and the cached train/validation trajectory sets):
# MJX pretraining, K seeds vmapped in one jit, checkpoint (no replay) and logs under $OUT.
#   STEPS=8000000 SEEDS=3 TL=520 bash experiments/gpu_pretrain.sh [extra pretrain.py flags]
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 experiments/pretrain.py --env mjx --seeds ${SEEDS:-3} --steps ${STEPS:-8000000} \
  --time-limit-s ${TL:-520} --checkpoint-dir "$OUT/ckpt" --no-replay-in-checkpoint \
  --out "$OUT/pretrain" --no-tqdm "$@" 2>&1 | grep -v "Failed to import" | tail -60
# a remote run returns files of limited size and folder depth: export each seed's agent (~1 MB,
# no env states / replay) and pack it; the full state (tens of MB) stays behind
python3 experiments/export_agents.py --checkpoint "$OUT/ckpt" --out "$OUT/agents" 2>&1 | grep -v "Failed to import"
tar -C "$OUT" -czf "$OUT/agents.tar.gz" agents && rm -rf "$OUT/agents" "$OUT/ckpt"
[ -d "$OUT/pretrain/tb" ] && tar -C "$OUT/pretrain" -cf "$OUT/pretrain/tb.tar" tb && rm -rf "$OUT/pretrain/tb"
ls -la "$OUT" "$OUT/pretrain"
