#!/usr/bin/env bash
# The issue's learning-curve benchmark: TAP-CrossQ, TAP-SAC and TAP-RND on CircleSquare, one seed
# each, for the configs' full 250k env steps, one after another (each has the machine to itself),
# then one table and one plot of them against the official implementation's published curves
# (docs/reference/circle-square-official.csv). On a 2-core CPU this takes about a day (CrossQ's
# ~690k updates are most of it); a GPU learner (`--set run.device=cuda`) shortens it.
#
#   bash scripts/circle-square-curves.sh [SYSTEM...]     (default: crossq sac rnd)
#
# Environment: SEED (default 0), TAP_SET (extra `--set` overrides for every run, space-separated,
# e.g. TAP_SET="task.total_env_steps=100000"). Run again after an interruption, the script resumes
# each run from its folder's last checkpoint and stored episodes (runs/cs-<system>-seed<SEED>).
set -euo pipefail
cd "$(dirname "$0")/.."
systems=("$@")
[ ${#systems[@]} -gt 0 ] || systems=(crossq sac rnd)
seed=${SEED:-0}
bash scripts/setup.sh
cargo build --release --locked --bin tap
tap=target/release/tap
overrides=()
for kv in ${TAP_SET:-}; do overrides+=(--set "$kv"); done
runs=()
for system in "${systems[@]}"; do
  run="cs-${system}-seed${seed}"
  runs+=("runs/${run}")
  echo "== ${system}: runs/${run}"
  "$tap" train --config "configs/circle_square_${system}.toml" \
    --set "run.name=${run}" --set "run.seed=${seed}" --set eval.every_s=300 \
    "${overrides[@]}" --no-progress
done
"$tap" compare "${runs[@]}" --metric eval/final_accuracy \
  --reference docs/reference/circle-square-official.csv \
  --reference-series crossq/train_final --reference-series sac/train_final \
  --reference-series rand_act/train_final \
  --out docs/img/circle-square-curves.png --csv docs/circle-square-curves.csv
