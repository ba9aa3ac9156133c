#!/usr/bin/env bash
# Actor scaling on real containers: total env steps/s with 1, 2 and 4 actor containers (each one
# `tap actor` process acting with the config's network) feeding a replay through a router, no
# learner; then, with 2 actors, the weight broadcast latency through the router container.
# Actors ignore the replay's rate limiter here, as nothing samples.
#
#   deploy/bench-actors.sh [--image tap:latest] [--configs "circle_square_crossq tactile_mnist_crossq"]
#                          [--actors "1 2 4"] [--seconds 30]
# Needs the image (deploy/build-image.sh) and target/release/tap on the host for the stats.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
image=tap:latest
configs="circle_square_crossq tactile_mnist_crossq"
actors="1 2 4"
seconds=30
while [ $# -gt 0 ]; do
  case "$1" in
    --image) image=$2; shift 2 ;;
    --configs) configs=$2; shift 2 ;;
    --actors) actors=$2; shift 2 ;;
    --seconds) seconds=$2; shift 2 ;;
    *) echo "bench-actors: unknown argument $1" >&2; exit 2 ;;
  esac
done
tap="$root/target/release/tap"
[ -x "$tap" ] || (cd "$root" && cargo build --release --locked --bin tap)
net=tapbench-$$
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
cleanup() {
  docker ps -aq --filter "label=tapbench=$$" | xargs -r docker rm -f >/dev/null
  docker network rm "$net" >/dev/null 2>&1 || true
}
trap cleanup EXIT
docker network create "$net" >/dev/null
run() { docker run -d --label "tapbench=$$" --network "$net" "$@" >/dev/null; }
inserted() {
  "$tap" stats --connect "tcp/127.0.0.1:$port" --config "$root/configs/$1.toml" --once --json \
    --timeout 5 2>/dev/null | python3 -c 'import json,sys,time; s=json.load(sys.stdin); print(s["transitions_inserted"], time.time())'
}

run --name "$net-router" -p "127.0.0.1:$port:7447" "$image" router --listen tcp/0.0.0.0:7447
printf '%-24s %7s %14s %12s\n' config actors "env steps/s" "per actor"
for config in $configs; do
  cfg=/opt/tap/configs/$config.toml
  run --name "$net-replay-$config" -e TAP_CONNECT="tcp/$net-router:7447" -e TAP_CONFIG="$cfg" \
    "$image" replay --dir /tmp/replay
  started=0
  for k in $actors; do
    while [ "$started" -lt "$k" ]; do
      started=$((started + 1))
      run --name "$net-actor-$config-$started" -e TAP_CONNECT="tcp/$net-router:7447" \
        -e TAP_CONFIG="$cfg" "$image" actor --ignore-rate-limiter --seed "$started"
    done
    sleep 10
    read -r n0 t0 < <(inserted "$config")
    sleep "$seconds"
    read -r n1 t1 < <(inserted "$config")
    python3 -c "r=($n1-$n0)/($t1-$t0); print(f'%-24s %7d %14.0f %12.0f' % ('$config', $k, r, r/$k))"
  done
  if [ "$config" = "$(echo $configs | cut -d' ' -f1)" ]; then
    "$tap" bench broadcast --connect "tcp/127.0.0.1:$port" --config "$root/configs/$config.toml" \
      --subscribers 2 --count 50 2>/dev/null | sed 's/^/  /'
  fi
  docker ps -aq --filter "label=tapbench=$$" --filter "name=$net-actor-$config" --filter "name=$net-replay-$config" \
    | xargs -r docker rm -f >/dev/null
done
