#!/usr/bin/env bash
# Load on one replay: N actor processes (random policy, real environments), each with its own
# zenoh session, publish through a `tap router` for SECONDS. Halfway, a quarter of them leave
# (SIGTERM) and as many new ones join; `tap bench sample` queries the replay as a learner would
# during the second half. At the end every actor stops (SIGTERM) and the script checks that the
# replay holds exactly what each actor counts as published (acknowledged), with no gap, and that
# the stats' totals are the sum over actors; it reports the replay's peak resident memory and
# the sample latencies. Exits non-zero if a check fails. With `--max-episodes N` the actors
# instead spend a budget of N episodes each at full speed and exit by themselves, all at once.
# With `--shards N` the replay is N shard processes (`tap replay --shard i/N`), the actors send
# to theirs and the sampler draws across them; the peak memory is the shards' summed.
#
#   deploy/load-actors.sh [--actors 64] [--seconds 300] [--task circle-square] [--shards 1]
#                         [--capacity 1000000] [--max-episodes N] [--binary target/release/tap]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
actors=64
seconds=300
task=circle-square
capacity=1000000
max_episodes=""
shards=1
tap="$root/target/release/tap"
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors=$2; shift 2 ;;
    --seconds) seconds=$2; shift 2 ;;
    --task) task=$2; shift 2 ;;
    --capacity) capacity=$2; shift 2 ;;
    --max-episodes) max_episodes=$2; shift 2 ;;
    --shards) shards=$2; shift 2 ;;
    --binary) tap=$2; shift 2 ;;
    *) echo "load-actors: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ -x "$tap" ] || (cd "$root" && cargo build --release --locked --bin tap)
work=$(mktemp -d)
run=load
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
endpoint=tcp/127.0.0.1:$port
declare -A pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -9 "$pid" 2>/dev/null || true; done
  kill -9 "${replay_pids[@]}" "${router_pid:-}" 2>/dev/null || true
}
replay_pids=()
trap cleanup EXIT
export RUST_LOG=info,zenoh=warn
"$tap" router --listen "$endpoint" > "$work/router.log" 2>&1 &
router_pid=$!
for ((s = 0; s < shards; s++)); do
  split=()
  [ "$shards" -gt 1 ] && split=(--shard "$s/$shards")
  "$tap" replay --run "$run" --connect "$endpoint" --dir "$work/replay-$s" --capacity "$capacity" \
    "${split[@]}" > "$work/replay-$s.log" 2>&1 &
  replay_pids+=($!)
done
start_actor() {
  local budget=()
  [ -n "$max_episodes" ] && budget=(--max-episodes "$max_episodes")
  "$tap" actor --run "$run" --task "$task" --connect "$endpoint" --id "load-$1" --envs 1 \
    --seed "$1" --ack-timeout-secs 60 --replay-shards "$shards" "${budget[@]}" \
    > "$work/actor-$1.log" 2>&1 &
  pids[$1]=$!
}
stop_actors() {
  for i in "$@"; do kill -TERM "${pids[$i]}" 2>/dev/null || true; done
  local failed=0
  for i in "$@"; do
    wait "${pids[$i]}" || { echo "load-actors: actor load-$i exited with an error" >&2; failed=1; }
    unset "pids[$i]"
  done
  return $failed
}
peak_rss=0
watch_rss() {
  local rss=0 one pid
  for pid in "${replay_pids[@]}"; do
    one=$(ps -o rss= -p "$pid" 2>/dev/null | tr -d ' ' || true)
    rss=$((rss + ${one:-0}))
  done
  [ "$rss" -gt "$peak_rss" ] && peak_rss=$rss
  return 0
}
sleep_watching() {
  local end=$((SECONDS + $1))
  while [ $SECONDS -lt $end ]; do watch_rss; sleep 5; done
}
sleep 2
for i in $(seq 0 $((actors - 1))); do start_actor "$i"; done
status=0
leave=0
if [ -n "$max_episodes" ]; then
  echo "load-actors: $actors actors on $task through $endpoint, $max_episodes episodes each" >&2
  for i in "${!pids[@]}"; do
    while kill -0 "${pids[$i]}" 2>/dev/null; do watch_rss; sleep 2; done
    wait "${pids[$i]}" || { echo "load-actors: actor load-$i exited with an error" >&2; status=1; }
    unset "pids[$i]"
  done
  echo "sample latency: not measured with --max-episodes" > "$work/sample.txt"
else
echo "load-actors: $actors actors on $task through $endpoint to $shards replay process(es)," \
  "$seconds s (logs in $work)" >&2
half=$((seconds / 2))
sleep_watching "$half"
leave=$((actors / 4))
stop_actors $(seq 0 $((leave - 1))) || status=1
for i in $(seq "$actors" $((actors + leave - 1))); do start_actor "$i"; done
"$tap" bench sample --connect "$endpoint" --run "$run" --batch 32 --interval-ms 20 \
  --replay-shards "$shards" \
  --seconds $((seconds - half - 15)) > "$work/sample.txt" 2> "$work/sample.log" &
sampler=$!
sleep_watching $((seconds - half))
wait "$sampler" || status=1
stop_actors "${!pids[@]}" || status=1
fi
sleep 2
"$tap" stats --connect "$endpoint" --run "$run" --once --json --timeout 5 > "$work/stats.json"
python3 - "$work" "$actors" "$leave" "$peak_rss" "${max_episodes:-0}" <<'EOF' || status=1
import json, pathlib, re, sys
work, actors, leave, peak_rss = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
budget = int(sys.argv[5])
stats = json.loads((work / "stats.json").read_text())
published, bad = {}, []
for log in sorted(work.glob("actor-*.log")):
    text = log.read_text()
    m = [l for l in text.splitlines() if "actor stopped" in l]
    n = re.search(r" episodes=(\d+)", m[-1]) if m else None
    if not n:
        bad.append(f"{log.name}: no closing count")
        continue
    published["load-" + log.stem.split("-", 1)[1]] = int(n.group(1))
for actor, n in published.items():
    if budget and n != budget:
        bad.append(f"{actor}: published {n} of its {budget}")
    a = stats["actors"].get(actor)
    if a is None or a["episodes"] != n or a["seq_gaps"] != 0:
        bad.append(f"{actor}: published {n}, replay {a and (a['episodes'], a['seq_gaps'])}")
total = sum(published.values())
by_actor = sum(a["episodes"] for a in stats["actors"].values())
print(f"actors: {len(published)} ({actors} at the start, {leave} left and {leave} joined halfway)")
print(f"episodes published (acknowledged): {total}; replay: inserted {stats['episodes_inserted']}, "
      f"sum over actors {by_actor}, stored {stats['episodes_stored']}, "
      f"transitions {stats['transitions_inserted']}")
dups = sum(a.get("duplicates", 0) for a in stats["actors"].values())
print(f"resends dropped as duplicates: {dups}; rejected: {stats['rejected_total']}; "
      f"disk refused: {stats.get('insert_failures', 0)}")
print(f"shards: {stats.get('shard') or 'whole'}")
print(f"replay peak RSS: {peak_rss / 1024:.0f} MiB; log {stats['storage']['log_bytes'] / 2**20:.0f} MiB")
print((work / "sample.txt").read_text().strip())
if total != stats["episodes_inserted"] or by_actor != total:
    bad.append("totals differ")
for b in bad:
    print("MISMATCH", b)
sys.exit(1 if bad else 0)
EOF
exit $status
