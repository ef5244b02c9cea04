#!/usr/bin/env bash
# Real-robot (CPU MuJoCo) evaluation of many exported agents in parallel, one process per
# (agent, payload, hidden seed), on a many-core machine:
#   JOBS=15 bash experiments/eval_agents.sh OUT_DIR AGENT_CKPT ...     (AGENT_CKPT: .../seedK/ckpt)
# Each writes OUT_DIR/<variant>_<seed>_p<kg>_h<hidden>.json (experiments/evaluate.py --policy,
# test set, mode); a table is printed last (Σ joint error 1e-2 rad and improvement).
set -uo pipefail
OUT=$1; shift
mkdir -p "$OUT"
JOBS=${JOBS:-15}; INFER=${INFER:-mode}; HIDDEN=${HIDDEN:-"0 1"}; N=${N:-100}
jobs_list() {
  for ck in "$@"; do
    tag=$(echo "$ck" | awk -F/ '{for (i=1;i<=NF;i++) if ($i ~ /^seed[0-9]+$/) print $(i-2) "_" $i}')
    for h in $HIDDEN; do
      if [ "$h" = 0 ]; then pls="0 0.9"; else pls="0"; fi
      for p in $pls; do echo "$ck $tag $p $h"; done
    done
  done
}
jobs_list "$@" | xargs -P "$JOBS" -L 1 bash -c 'python3 experiments/evaluate.py --policy "$0" --trajectories test --n '"$N"' \
  --payload "$2" --hidden-seed "$3" --inference '"$INFER"' --out "'"$OUT"'/tmp_$1_p$2_h$3" --json-name eval.json > "'"$OUT"'/$1_p$2_h$3.log" 2>&1;
  mv "'"$OUT"'/tmp_$1_p$2_h$3/eval.json" "'"$OUT"'/$1_p$2_h$3.json" 2>/dev/null; rm -rf "'"$OUT"'/tmp_$1_p$2_h$3"'
python3 - "$OUT" <<'PY'
import glob, json, os, sys
for p in sorted(glob.glob(os.path.join(sys.argv[1], "*.json"))):
    e = json.load(open(p))["entries"]
    b, m = e[0], e[-1]
    print(f"{os.path.basename(p)[:-5]:34s} Σ {m['sum_error_1e-2rad']:5.2f} (baseline {b['sum_error_1e-2rad']:5.2f}, "
          f"{b['sum_error_1e-2rad'] / m['sum_error_1e-2rad']:4.2f}x)  EE {m['ee_error_cm']:4.2f} cm "
          f"({b['ee_error_cm'] / m['ee_error_cm']:4.2f}x)  aborts {m['aborts']}")
PY
