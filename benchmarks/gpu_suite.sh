#!/usr/bin/env bash
# One GPU command for the throughput benchmarks (installs the wheels in .whl/ offline; writes under $OUT).
#   bash benchmarks/gpu_suite.sh
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
cp benchmarks/results/sac_update.json "$OUT/sac_update.json" 2>/dev/null
timeout ${SAC_T:-150} python3 benchmarks/sac_update.py --batch 128 4096 --rounds 5 --slow-rounds 2 --out "$OUT/sac_update.json" 2>&1 | grep -v "Failed to import"
timeout ${ENV_T:-380} python3 benchmarks/env_throughput.py --num-envs ${ENVS:-1024 4096 16384 65536} --steps 10 --reps 3 --out "$OUT/env_throughput.json" 2>&1 | grep -v "Failed to import"
