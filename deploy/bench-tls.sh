#!/usr/bin/env bash
# What TLS costs: the learner's sample latency (`tap bench sample`) and the weight broadcast's
# latency (`tap bench broadcast`) through a `tap router`, once over plain TCP and once over
# mutual TLS (`tap deploy tls` certificates), everything else equal. The TLS router runs with its
# access rules off, so that the benchmarks' sessions (one identity each) may do what several
# roles do; the rules cost the same with either transport.
#
#   deploy/bench-tls.sh [--seconds 20] [--episodes 4000] [--binary target/release/tap]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
seconds=20
episodes=4000
tap="$root/target/release/tap"
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --binary) tap=$2; shift 2 ;;
    *) echo "bench-tls: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ -x "$tap" ] || (cd "$root" && cargo build --release --locked --bin tap)
work=$(mktemp -d)
pids=()
cleanup() { for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done; }
trap cleanup EXIT
export RUST_LOG=warn,zenoh=error
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
"$tap" deploy tls --out "$work/tls" --actor bench --router-name 127.0.0.1 >/dev/null 2>&1
flags() { echo --tls-ca "$work/tls/ca.pem" --tls-cert "$work/tls/$1.pem" --tls-key "$work/tls/$1.key"; }

measure() { # transport
  local transport=$1 port endpoint router_args=() tls_replay=() tls_actor=() tls_obs=() tls_learner=()
  port=$(free_port)
  endpoint=$transport/127.0.0.1:$port
  if [ "$transport" = tls ]; then
    router_args=(--zenoh-config "$work/tls/router-tls.json5" --cfg access_control/enabled:false)
    read -ra tls_replay <<< "$(flags replay)"
    read -ra tls_actor <<< "$(flags actor-bench)"
    read -ra tls_obs <<< "$(flags observer)"
    read -ra tls_learner <<< "$(flags learner)"
  fi
  "$tap" router --listen "$endpoint" "${router_args[@]}" > "$work/router-$transport.log" 2>&1 &
  pids+=($!)
  "$tap" replay --run "bench-$transport" --connect "$endpoint" --dir "$work/replay-$transport" \
    "${tls_replay[@]}" > "$work/replay-$transport.log" 2>&1 &
  pids+=($!)
  "$tap" actor --run "bench-$transport" --connect "$endpoint" --id bench --envs 4 \
    --max-episodes "$episodes" "${tls_actor[@]}" > "$work/actor-$transport.log" 2>&1
  echo "== $transport"
  "$tap" bench sample --connect "$endpoint" --run "bench-$transport" --batch 32 \
    --seconds "$seconds" "${tls_obs[@]}"
  "$tap" bench broadcast --connect "$endpoint" --subscribers 4 --count 50 \
    --config "$root/configs/circle_square_crossq.toml" "${tls_learner[@]}" 2>/dev/null | tail -2
}
measure tcp
measure tls
