#!/usr/bin/env bash
# One GPU command: ILC distilled into a policy in the MJX env alone (experiments/distill_ilc_mjx.py),
# the variants named side by side on one GPU (one process each), each packed as $OUT/<variant>.tar.gz
# (ckpt/, best/ckpt/, distill.json, log.txt) with $OUT/distill_gpu.json (the variants' curves). Prints a table last.
#   EPISODES=8192 BATCH=4096 TL=400 bash experiments/gpu_distill.sh [variant ...]   (default: payload nopayload)
# TL: no DAgger round starts after TL seconds (the final fit still runs); KILL_S (560) stops a process,
# whose latest round's clone and distill.json are then packed. NO_WHEELS=1 skips installing
# .whl/ (a machine that has MuJoCo); ENVKIND=toy tests the script on a CPU. EXTRA: more arguments for
# every variant's distill_ilc_mjx.py (e.g. EXTRA="--fit-capacity 2097152").
# Resumable 10-minute calls: RESUMABLE=1 keeps each variant's run in $WORK (default runs/gpu_distill,
# inside the working tree, so it stays on a machine between calls) with its resume data; a later call
# with RESUME=1 and the same settings continues it (ROUNDS is then the total). The packed .tar.gz
# leave the resume data out.
set -uo pipefail
[ -n "${NO_WHEELS:-}" ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl && export PYTHONPATH="$HOME/site:$PWD" || exit 1
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
EPISODES=${EPISODES:-8192}; BATCH=${BATCH:-4096}; TL=${TL:-400}; ROUNDS=${ROUNDS:-8}
ROUND_STEPS=${ROUND_STEPS:-20000}; FINAL_STEPS=${FINAL_STEPS:-100000}
declare -A V
V[payload]=""                                  # the default randomisation: disturbances and a hand payload U(0, 1.5) kg
V[nopayload]="--override env.payload_kg=0,0"   # never attaches a payload (the "unseen payload" row)
V[payload_256]="--override sac.actor_hidden_sizes=256,256"                        # a wider actor
V[payload_256_s1]="--override sac.actor_hidden_sizes=256,256 --seed 1 --override bc.seed=1"   # its second seed
V[nopayload_256]="--override env.payload_kg=0,0 --override sac.actor_hidden_sizes=256,256"
V[nopayload_256_s1]="${V[nopayload_256]} --seed 1 --override bc.seed=1"   # its second seed
# a residual on the PI law tuned over 0 and 0.9 kg (results/pi_baseline/pi_baseline_robust.json): ILC teaches
# the policy's part on top of it, with the policy's full authority (residual_scale 1)
RESID="--override mdp.base_kp=0.4 --override mdp.base_ki=0.3 --override sac.actor_hidden_sizes=256,256"
V[resid_256]="$RESID"
V[resid_256_nopayload]="$RESID --override env.payload_kg=0,0"
NAMES=("$@"); [ ${#NAMES[@]} -eq 0 ] && NAMES=(payload nopayload)
FRAC=$(python3 -c "print(min(0.9, 0.92 / ${#NAMES[@]}))")
command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
W=${WORK:-/tmp/distill_work}; RES_ARGS=()
if [ -n "${RESUME:-}" ]; then RES_ARGS=(--resume); W=${WORK:-runs/gpu_distill}
elif [ -n "${RESUMABLE:-}" ]; then RES_ARGS=(--resumable); W=${WORK:-runs/gpu_distill}  # a fresh run per named variant
else rm -rf "$W"; fi
mkdir -p "$W"
[ -n "${RESUMABLE:-}" ] && [ -z "${RESUME:-}" ] && for n in "${NAMES[@]}"; do rm -rf "${W:?}/$n" "$W/$n.log"; done
PIDS=()
for n in "${NAMES[@]}"; do
  [ -v "V[$n]" ] || { echo "unknown variant $n (known: ${!V[*]})"; exit 2; }
  [ "${ENVKIND:-mjx}" = toy ] && V[$n]=""
  XLA_PYTHON_CLIENT_MEM_FRACTION=$FRAC timeout "${KILL_S:-560}" python3 experiments/distill_ilc_mjx.py --env "${ENVKIND:-mjx}" \
    --episodes "$EPISODES" --batch "$BATCH" --dagger-rounds "$ROUNDS" --round-bc-steps "$ROUND_STEPS" \
    --override bc.batch_size=1024 --override bc.steps="$FINAL_STEPS" --time-limit-s "$TL" ${V[$n]} ${EXTRA:-} "${RES_ARGS[@]}" --out "$W/$n" >> "$W/$n.log" 2>&1 &
  PIDS+=($!)
done
FAILED=()
for i in "${!NAMES[@]}"; do
  wait "${PIDS[$i]}"; rc=$?
  [ $rc -eq 0 ] || FAILED+=("${NAMES[$i]} ($([ $rc -eq 124 ] && echo "stopped at KILL_S" || echo "exit $rc"))")
done
for n in "${NAMES[@]}"; do
  cp "$W/$n.log" "$W/$n/log.txt" 2>/dev/null
  tar -C "$W/$n" --exclude=./resume -czf "$OUT/$n.tar.gz" .
  grep -v "Failed to import" "$W/$n.log" | tail -4
done
python3 - "$W" "$OUT/distill_gpu.json" "${NAMES[@]}" <<'EOF'
import json, os, sys
w, out, names = sys.argv[1], sys.argv[2], sys.argv[3:]
rows = {}
for n in names:
    p = os.path.join(w, n, "distill.json")
    rows[n] = json.load(open(p)) if os.path.exists(p) else None
json.dump(rows, open(out, "w"), indent=1)
print(f"{'variant':<14} {'teacher Σ':>15} {'base':>6}  rounds (improvement@wall s)  final  wall")
for n, d in rows.items():
    if d is None:
        print(f"{n:<14} (no result)"); continue
    t = d["teacher"]["sum_error_per_iteration"]
    rs = " ".join(f"{r['improvement_x']:.2f}@{r['wall_s']:.0f}" for r in d["rounds"])
    fin = f"{d['final']['improvement_x']:.2f}x" if d.get("final") else "(none)"
    b = d.get("best")
    bst = f"best {b['improvement_x']:.2f}x ({b['stage']}, {b['wall_s']:.0f} s)" if b else "best (none)"
    print(f"{n:<14} {t[0]:7.2f}->{t[-1]:6.2f} {d['validation_baseline']['sum_error']:6.2f} {rs}  {fin} {d['wall_s']:.0f}s {bst}")
EOF
# a variant that did not finish (crashed, or stopped at KILL_S without its final clone) fails the command;
# what it wrote is packed above all the same
[ ${#FAILED[@]} -eq 0 ] || { echo "not finished: ${FAILED[*]}"; exit 1; }
