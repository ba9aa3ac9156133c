#!/usr/bin/env bash
# The CircleSquare learning curves: TAP-CrossQ, TAP-SAC and TAP-RND on CircleSquare, one seed
# each (or several), for the configs' full 250k env steps or to a stop inside that schedule, then
# one table and one plot of them against the official implementation's published curves
# (docs/reference/circle-square-official.csv); with several seeds the table also gives each
# system's mean and spread over them. On a 2-core CPU the full runs take about a day one after
# another (CrossQ's ~690k updates are most of it); JOBS=2 runs two at once, which on 2 cores
# costs each run little (`tap train` gives libtorch one thread, and once the UTD has ramped the
# actors mostly wait for the learner). A GPU learner (`TAP_SET=run.device=cuda`) shortens it.
#
#   bash scripts/circle-square-curves.sh [SYSTEM...]     (default: crossq sac rnd)
#   SEEDS="0 1 2" STOP=60000 SAMPLED_EVAL=512 JOBS=2 OUT=circle-square-crossq-seeds \
#     bash scripts/circle-square-curves.sh crossq        (three seeds to 60k of the 250k schedule)
#
# Environment: SEEDS (space-separated, default SEED, default 0), STOP (stop each run at this
# many env steps of its schedule, `task.stop_at_env_steps`; a later run with a larger STOP goes
# on), SAMPLED_EVAL (evaluate each run's checkpoint with this many episodes of the sampling
# policy, as the official curves are, before the table), JOBS (runs at once, default 1; with
# more than one, each run's log goes to runs/<run>.log), OUT (the table's and plot's name,
# docs/OUT.csv and docs/img/OUT.png; default circle-square-curves), TAP_SET (extra `--set`
# overrides for every run, space-separated, e.g. TAP_SET="agent.utd_end=2"). Run again after an
# interruption, the script resumes each run from its folder's last checkpoint and stored
# episodes (runs/cs-<system>-seed<SEED>).
set -euo pipefail
cd "$(dirname "$0")/.."
systems=("$@")
[ ${#systems[@]} -gt 0 ] || systems=(crossq sac rnd)
read -r -a seeds <<<"${SEEDS:-${SEED:-0}}"
out=${OUT:-circle-square-curves}
bash scripts/setup.sh
cargo build --release --locked --bin tap
tap=target/release/tap
overrides=()
for kv in ${TAP_SET:-}; do overrides+=(--set "$kv"); done
[ -z "${STOP:-}" ] || overrides+=(--set "task.stop_at_env_steps=${STOP}")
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
for seed in "${seeds[@]}"; do
  for system in "${systems[@]}"; do
    run="cs-${system}-seed${seed}"
    runs+=("runs/${run}")
    cmd=("$tap" train --config "configs/circle_square_${system}.toml"
      --set "run.name=${run}" --set "run.seed=${seed}" --set eval.every_s=300
      "${overrides[@]}" --no-progress)
    if [ "$jobs_at_once" -le 1 ]; then
      echo "== ${system}, seed ${seed}: runs/${run}"
      "${cmd[@]}"
      continue
    fi
    while [ "${#pids[@]}" -ge "$jobs_at_once" ]; do wait_one; done
    echo "== ${system}, seed ${seed}: runs/${run} (log: runs/${run}.log)"
    "${cmd[@]}" >>"runs/${run}.log" 2>&1 &
    pids+=("$!")
  done
done
while [ "${#pids[@]}" -gt 0 ]; do wait_one; done
[ "$failed" -eq 0 ] || exit 1
if [ -n "${SAMPLED_EVAL:-}" ]; then
  for run in "${runs[@]}"; do
    "$tap" eval --checkpoint "$run" --stochastic --episodes "$SAMPLED_EVAL"
  done
fi
"$tap" compare "${runs[@]}" --metric eval/final_accuracy \
  --reference docs/reference/circle-square-official.csv \
  --reference-series crossq/train_final --reference-series sac/train_final \
  --reference-series rand_act/train_final \
  --out "docs/img/${out}.png" --csv "docs/${out}.csv"
