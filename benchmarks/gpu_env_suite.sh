#!/usr/bin/env bash
# The MJX env's GPU throughput measurements in priority order, each under its own timeout so a
# run cut short still leaves the rows it finished (installs the wheels in .whl/ offline; writes under
# $OUT). The timeouts add up to 550 s, so the script fits a 600 s limit per command, install included.
#   SRCP_GIT_COMMIT=<sha> bash benchmarks/gpu_env_suite.sh
# Then, on the development machine:
#   python benchmarks/merge_throughput.py --run <name> <files_at>/*.json
set -uo pipefail
: "${SRCP_GIT_COMMIT:?set SRCP_GIT_COMMIT: the device copy has no .git}"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false SRCP_GIT_COMMIT
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
B=(python3 benchmarks/env_throughput.py --constructions rotor --steps 10 --reps 3)
run() {  # run <timeout s> <name> <args...>: the rows as they finish, then the exit status (124: timed out)
    local t=$1 name=$2; shift 2
    timeout -k 10 "$t" "${B[@]}" "$@" --out "$OUT/$name.json" 2>&1 | grep -E "^\{'workload'|rror" | cut -c1-220
    echo "$name rc=${PIPESTATUS[0]}"
}
# the env's GPU numerics: parity with the CPU robot (tree step by default), lean/tree vs MuJoCo C
# (at cd956bb 11 of these tests took 100 s on an H100; a 100 s timeout cut the rest)
timeout -k 10 150 python3 -m pytest -q -rfE -p no:cacheprovider tests/test_mjx_env.py tests/test_tree_step.py \
    tests/test_lean_step.py 2>&1 | tail -6
echo "pytest rc=${PIPESTATUS[0]}"
run 140 a_full_tree --skip-physics --num-envs 1024 4096 16384 65536 --physics-steps tree  # the default on GPU
run 110 b_phys      --skip-full --num-envs 16384 65536 --physics-steps tree lean mjx  # + mujoco.batch, all threads
run 90  c_full_lean --skip-physics --num-envs 16384 65536 --physics-steps lean
run 60  d_full_mjx  --skip-physics --num-envs 16384 --physics-steps mjx
