#!/bin/bash
# Alternated A/B of `cbf-envs bench --quick` between two checkouts on a shared machine:
#   scripts/ab_bench.sh A_DIR B_DIR OUT_PREFIX [ROUNDS]
# writes OUT_PREFIX_a_<r>.json / OUT_PREFIX_b_<r>.json (and the load before each run);
# compare them with scripts/ab_table.py OUT_PREFIX.
set -e
A=$1; B=$2; OUT=$3; R=${4:-5}
PY=${PYTHON:-/work/venv/bin/python}
for r in $(seq 1 "$R"); do
  for side in a b; do
    if [ $side = a ]; then d=$A; else d=$B; fi
    (cd "$d" && uptime > "${OUT}_${side}_$r.load" \
      && timeout 300 "$PY" -m agents.cli bench --quick --json > "${OUT}_${side}_$r.json")
  done
done
