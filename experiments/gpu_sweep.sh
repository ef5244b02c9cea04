#!/usr/bin/env bash
# One GPU command: MJX pretraining of several option variants side by side on one GPU (one process
# per variant, SEEDS seeds vmapped in each), then each seed's agent exported (~1 MB) and packed.
#   SEEDS=3 TL=470 bash experiments/gpu_sweep.sh [variant ...]     (default: every variant below)
#   RESUME=runs/sweep1 ... : continue each variant from <RESUME>/<variant>.tar.gz of an earlier call
#                            (its checkpoint without replay, and its evals.jsonl / summary.json)
# Writes $OUT/<variant>.tar.gz (pretrain/{summary.json,evals.jsonl,metrics.csv}, log.txt, agents/,
# ck/ = the latest checkpoint without replay) and $OUT/sweep.json (experiments/sweep_report.py:
# per variant and seed the validation curve, the final Σ and the first cumulative wall-clock at
# 2x / 3x / 4x); few files, because a device call returns at most 8. Prints its table last.
# NO_WHEELS=1 skips installing .whl/ (a machine that has MuJoCo); ENVKIND=toy tests the script on a CPU.
set -uo pipefail
[ -n "${NO_WHEELS:-}" ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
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
# residual on the PI law tuned over 0 and 0.9 kg (results/pi_baseline/pi_baseline_robust.json)
V[plus_resid]="$PLUS --override sac.target_entropy_concentration=50 --override env.payload_kg=0,1.5 --override mdp.base_kp=0.4 --override mdp.base_ki=0.3 --override mdp.residual_scale=0.3 --override sac.actor_head_init=zeros"
# the same with the pull toward the base law and wider exploration that worked on the robot
V[plus_resid_prior]="$PLUS --override sac.target_entropy_concentration=20 --override env.payload_kg=0,1.5 --override mdp.base_kp=0.4 --override mdp.base_ki=0.3 --override mdp.residual_scale=0.3 --override sac.actor_head_init=zeros --override sac.actor_prior_weight=3"
# the same without a payload in pretraining (so the "unseen payload" claim can be judged)
V[plus_resid_prior_nopayload]="$PLUS --override sac.target_entropy_concentration=20 --override mdp.base_kp=0.4 --override mdp.base_ki=0.3 --override mdp.residual_scale=0.3 --override sac.actor_head_init=zeros --override sac.actor_prior_weight=3"
NAMES=("$@"); [ ${#NAMES[@]} -eq 0 ] && NAMES=(paper plus plus_nopayload plus_resid)
FRAC=$(python3 -c "print(min(0.9, 0.92 / ${#NAMES[@]}))")
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
W=/tmp/sweep_work; rm -rf "$W"; mkdir -p "$W"
for n in "${NAMES[@]}"; do
  [ -v "V[$n]" ] || { echo "unknown variant $n (known: ${!V[*]})"; exit 2; }
  mkdir -p "$W/$n"
  FLAGS="$([ "${ENVKIND:-mjx}" = mjx ] && echo --randomize) --seeds $SEEDS ${V[$n]}"
  if [ -n "${RESUME:-}" ]; then  # configs come from the checkpoint; only steps / eval_every may change
    tar -C "$W/$n" -xzf "$RESUME/$n.tar.gz" || { echo "no $RESUME/$n.tar.gz"; exit 2; }
    rm -rf "$W/$n/agents"; mv "$W/$n/log.txt" "$W/$n/log_prev.txt" 2>/dev/null; FLAGS="--resume"
  fi
  XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC python3 experiments/pretrain.py --env "${ENVKIND:-mjx}" $FLAGS \
    --steps "$STEPS" --eval-every "$EVAL_EVERY" --time-limit-s "$TL" --checkpoint-dir "$W/$n/ck" \
    --no-replay-in-checkpoint --out "$W/$n/pretrain" --no-tqdm > "$W/$n/log.txt" 2>&1 &
done
wait
for n in "${NAMES[@]}"; do
  python3 experiments/export_agents.py --checkpoint "$W/$n/ck" --out "$W/$n/agents" > "$W/$n/export.txt" 2>&1
  rm -rf "$W/$n/pretrain/tb"
  latest=$(cat "$W/$n/ck/latest" 2>/dev/null)  # keep only the latest checkpoint
  [ -n "$latest" ] && find "$W/$n/ck" -mindepth 1 -maxdepth 1 -type d ! -name "$(basename "$latest")" -exec rm -rf {} +
  tar -C "$W/$n" -czf "$OUT/$n.tar.gz" .
  grep -v "Failed to import" "$W/$n/log.txt" | tail -3
done
python3 experiments/sweep_report.py --sweep "$W" --out "$OUT/sweep.json"
