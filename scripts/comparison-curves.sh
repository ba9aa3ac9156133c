#!/usr/bin/env bash
# The comparison systems' CircleSquare learning curves at one wall-clock budget each
# (docs/comparison-systems.md): HAM, PPO-TAP, PPO-LSTM and TAP-CrossQ-LSTM, one after another so
# each has the machine to itself, each stopped with SIGINT after MINUTES (tap train then
# checkpoints and runs its final evaluation), then one table and one plot of them all.
#
#   bash scripts/comparison-curves.sh [MINUTES] [SYSTEM...]     (default 15; all four)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-15}
shift || true
systems=("$@")
[ ${#systems[@]} -gt 0 ] || systems=(ham ppo ppo_lstm crossq_lstm)
bash scripts/setup.sh
cargo build --release --locked --bin tap
tap=target/release/tap
for system in "${systems[@]}"; do
  echo "== ${system}: ${minutes} minutes"
  timeout -s INT -k 300 "$((minutes * 60))" "$tap" train \
    --config "configs/circle_square_${system}.toml" \
    --set "run.name=cmp-${system}" --set eval.every_s=60 --no-progress || true
done
runs=()
for system in "${systems[@]}"; do runs+=("runs/cmp-${system}"); done
"$tap" compare "${runs[@]}" --out docs/img/comparison-circle-square.png \
  --csv docs/comparison-circle-square.csv
