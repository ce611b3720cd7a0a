#!/usr/bin/env bash
# The runs behind docs/results.md. Run from the repository root with the venv active
# (or PY=.venv/bin/python); outputs go to runs/ (git-ignored). Wall-clock times on the
# 2-core machine are in docs/results.md. Every run and evaluation is seeded.
set -euo pipefail
PY=${PY:-.venv/bin/python}
CLI=${CLI:-.venv/bin/cbf-envs}
mkdir -p runs/eval

# 1. Training (train() defaults: PPO, progress reward, see docs/results.md).
$CLI train surveillance --shield    --timesteps 200000 --seed 0 --out runs/surveillance-ppo-shield-s0 --no-progress
$CLI train surveillance --no-shield --timesteps 200000 --seed 0 --out runs/surveillance-ppo-noshield-s0 --no-progress
$CLI train random       --shield    --timesteps 200000 --seed 0 --out runs/random-ppo-shield-s0 --no-progress
$CLI train random       --no-shield --timesteps 200000 --seed 0 --out runs/random-ppo-noshield-s0 --no-progress
# longer shielded runs, to see whether more experience closes the gap (same seed, so the
# first 200k steps of the surveillance 1M run are those of the 200k run)
$CLI train surveillance --shield    --timesteps 1000000 --seed 0 --out runs/surveillance-ppo-shield-1M-s0 --no-progress
$CLI train random       --shield    --timesteps 1000000 --seed 0 --out runs/random-ppo-shield-1M-s0 --no-progress

# 2. Evaluation on surveillance: full 6000-step episodes, seeds 0..9.
$PY scripts/eval_run.py surveillance baseline --episodes 10 --json runs/eval/surv-baseline.json
for run in surveillance-ppo-noshield-s0 surveillance-ppo-shield-s0 surveillance-ppo-shield-1M-s0; do
  shield=--shield; [[ $run == *noshield* ]] && shield=--no-shield
  $PY scripts/eval_run.py surveillance runs/$run/model.zip $shield --episodes 10 --json runs/eval/surv-$run-det.json
  $PY scripts/eval_run.py surveillance runs/$run/model.zip $shield --episodes 10 --stochastic --json runs/eval/surv-$run-stoch.json
done
$PY scripts/eval_run.py surveillance runs/surveillance-ppo-shield-1M-s0/model.zip --shield --episodes 50 --stochastic \
  --json runs/eval/surv-surveillance-ppo-shield-1M-s0-stoch50.json

# 3. Evaluation on RandomLasso: 100 raw maps (check=False), seeds 0..99, 3000 steps each.
RAW='{"check": false}'
$PY scripts/eval_run.py random baseline --episodes 100 --env-kwargs "$RAW" --json runs/eval/random-baseline.json
$PY scripts/eval_run.py random runs/random-ppo-shield-s0/model.zip --shield --episodes 100 --env-kwargs "$RAW" --json runs/eval/random-ppo-shield.json
$PY scripts/eval_run.py random runs/random-ppo-noshield-s0/model.zip --no-shield --episodes 100 --env-kwargs "$RAW" --json runs/eval/random-ppo-noshield.json
$PY scripts/eval_run.py random runs/random-ppo-shield-1M-s0/model.zip --shield --episodes 100 --env-kwargs "$RAW" --json runs/eval/random-ppo-shield-1M.json

# 4. Table and curves.
$PY scripts/make_table.py runs/eval/surv-baseline.json runs/eval/surv-surveillance-ppo-noshield-s0-{det,stoch}.json \
  runs/eval/surv-surveillance-ppo-shield-s0-{det,stoch}.json runs/eval/surv-surveillance-ppo-shield-1M-s0-{det,stoch,stoch50}.json \
  > runs/eval/table-surveillance.md
$PY scripts/make_table.py runs/eval/random-{baseline,ppo-noshield,ppo-shield,ppo-shield-1M}.json > runs/eval/table-random.md
$PY scripts/random_breakdown.py runs/eval/random-{baseline,ppo-noshield,ppo-shield,ppo-shield-1M}.json > runs/eval/table-random-templates.md
$PY scripts/plot_curves.py docs/training_curves.png \
  "surveillance PPO+shield=runs/surveillance-ppo-shield-s0" \
  "surveillance PPO (no shield)=runs/surveillance-ppo-noshield-s0" \
  "surveillance PPO+shield, 1M=runs/surveillance-ppo-shield-1M-s0" \
  "RandomLasso PPO+shield=runs/random-ppo-shield-s0" \
  "RandomLasso PPO (no shield)=runs/random-ppo-noshield-s0" \
  "RandomLasso PPO+shield, 1M=runs/random-ppo-shield-1M-s0"
