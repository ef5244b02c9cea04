#!/usr/bin/env bash
# One GPU command: MJX pretraining of several option variants side by side on one GPU (one process
# per variant, SEEDS seeds vmapped in each), then each seed's agent exported (~1 MB) and packed.
#   SEEDS=3 TL=470 bash experiments/gpu_sweep.sh [variant ...]     (default: every variant below)
# Writes $OUT/<variant>/{pretrain/summary.json,evals.jsonl,...} and $OUT/agents_<variant>.tar.gz;
# prints one line per variant and seed last (validation Σ and improvement on the nominal MJX env).
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
SEEDS=${SEEDS:-3}; TL=${TL:-470}; STEPS=${STEPS:-30000000}; EVAL_EVERY=${EVAL_EVERY:-300000}
# A payload-sized disturbance: about the p95 of the 0.9 kg payload's gravity torque per joint over the
# validation trajectories (nominal model), N m.
DIST="0.5,6,3.5,4,1.3,1.3,0.2"
PLUS="--override mdp.correct_velocity=false --override sac.beta_param_scale=300 --override mdp.err_scale_mult=2 --override env.link_mass=0.8,1.2 --override env.disturbance_torque=$DIST"
declare -A V
V[paper]=""                                                          # the paper's configuration
V[plus]="$PLUS --override sac.target_entropy_concentration=50 --override env.payload_kg=0,1.5"
V[plus_nopayload]="$PLUS --override sac.target_entropy_concentration=50"   # never attaches a payload
V[plus_c150]="$PLUS --override sac.target_entropy_concentration=150 --override env.payload_kg=0,1.5"
NAMES=("$@"); [ ${#NAMES[@]} -eq 0 ] && NAMES=(paper plus plus_nopayload plus_c150)
FRAC=$(python3 -c "print(min(0.9, 0.92 / ${#NAMES[@]}))")
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
for n in "${NAMES[@]}"; do
  [ -v "V[$n]" ] || { echo "unknown variant $n (known: ${!V[*]})"; exit 2; }
  mkdir -p "$OUT/$n"
  XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC python3 experiments/pretrain.py --env mjx --randomize --seeds "$SEEDS" \
    --steps "$STEPS" --eval-every "$EVAL_EVERY" --time-limit-s "$TL" --checkpoint-dir "/tmp/ck_$n" \
    --no-replay-in-checkpoint --out "$OUT/$n/pretrain" --no-tqdm ${V[$n]} > "$OUT/$n/log.txt" 2>&1 &
done
wait
for n in "${NAMES[@]}"; do
  python3 experiments/export_agents.py --checkpoint "/tmp/ck_$n" --out "$OUT/$n/agents" > "$OUT/$n/export.txt" 2>&1 \
    && tar -C "$OUT/$n" -czf "$OUT/agents_$n.tar.gz" agents && rm -rf "$OUT/$n/agents"
  [ -d "$OUT/$n/pretrain/tb" ] && rm -rf "$OUT/$n/pretrain/tb"
  grep -v "Failed to import" "$OUT/$n/log.txt" | tail -3
done
python3 - "$OUT" "${NAMES[@]}" <<'PY'
import json, sys, os
out, names = sys.argv[1], sys.argv[2:]
for n in names:
    p = os.path.join(out, n, "pretrain", "evals.jsonl")
    rows = [json.loads(l) for l in open(p)] if os.path.exists(p) else []
    for r in rows[-1:]:
        ps = r["per_seed"]
        print(f"{n:16s} steps {r['env_steps']:>9d} wall {r['wall_s']:6.0f}s  Σ {['%.2f' % x for x in ps['eval/joint_err_sum_1e2rad']]}  x {['%.2f' % x for x in ps['eval/improvement_x']]}")
    first3 = next((r for r in rows if max(r["per_seed"]["eval/improvement_x"]) >= 3.0), None)
    print(f"{n:16s} first eval with a seed >= 3x: {None if first3 is None else (first3['env_steps'], round(first3['wall_s']))}")
PY
