#!/usr/bin/env bash
# The CircleSquare learning curves: TAP-CrossQ, TAP-SAC and TAP-RND on CircleSquare, one seed
# each, for the configs' full 250k env steps, then one table and one plot of them against the
# official implementation's published curves (docs/reference/circle-square-official.csv). On a
# 2-core CPU this takes about a day one after another (CrossQ's ~690k updates are most of it);
# JOBS=2 runs two at once, which on 2 cores costs each run little (`tap train` gives libtorch one
# thread, and once the UTD has ramped the actors mostly wait for the learner). A GPU learner
# (`TAP_SET=run.device=cuda`) shortens it.
#
#   bash scripts/circle-square-curves.sh [SYSTEM...]     (default: crossq sac rnd)
#
# Environment: SEED (default 0), JOBS (runs at once, default 1; with more than one, each run's
# log goes to runs/<run>.log), TAP_SET (extra `--set` overrides for every run, space-separated,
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
jobs_at_once=${JOBS:-1}
runs=()
pids=()
failed=0
# Waits for one of the running trainings; a failed one fails the script once all have ended.
wait_one() {
  local status=0
  wait -n "${pids[@]}" || status=$?
  [ "$status" -eq 0 ] || { echo "a training run failed (exit $status)" >&2; failed=1; }
  local alive=()
  for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive+=("$pid"); done
  pids=("${alive[@]}")
}
mkdir -p runs
for system in "${systems[@]}"; do
  run="cs-${system}-seed${seed}"
  runs+=("runs/${run}")
  cmd=("$tap" train --config "configs/circle_square_${system}.toml"
    --set "run.name=${run}" --set "run.seed=${seed}" --set eval.every_s=300
    "${overrides[@]}" --no-progress)
  if [ "$jobs_at_once" -le 1 ]; then
    echo "== ${system}: runs/${run}"
    "${cmd[@]}"
    continue
  fi
  while [ "${#pids[@]}" -ge "$jobs_at_once" ]; do wait_one; done
  echo "== ${system}: runs/${run} (log: runs/${run}.log)"
  "${cmd[@]}" >>"runs/${run}.log" 2>&1 &
  pids+=("$!")
done
while [ "${#pids[@]}" -gt 0 ]; do wait_one; done
[ "$failed" -eq 0 ] || exit 1
"$tap" compare "${runs[@]}" --metric eval/final_accuracy \
  --reference docs/reference/circle-square-official.csv \
  --reference-series crossq/train_final --reference-series sac/train_final \
  --reference-series rand_act/train_final \
  --out docs/img/circle-square-curves.png --csv docs/circle-square-curves.csv
