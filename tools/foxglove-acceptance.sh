#!/usr/bin/env bash
# Foxglove acceptance: the real Foxglove Studio 1.48 (in headless Chromium,
# through the workplace's studio check; FOXGLOVE_CHECK names it) against
# this server, for
#   1. the live endpoint, pressing Studio's Teleop panel, setting a gain in
#      its Parameters panel and publishing from its 3D panel, each checked
#      through our own HTTP API and the session's recorded events;
#   2. a running session's recording, opened by URL from the server;
#   3. a finished recording, by URL and as a file.
# Each Studio run must pass; screenshots and summaries go to $OUT.
#
#   tools/foxglove-acceptance.sh            # OUT=target/foxglove-acceptance
#
# Not part of `cargo test`: the check needs Chromium and Studio's npm
# packages, which it installs on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
CHECK=${FOXGLOVE_CHECK:-../shared/tools/foxglove-studio/check}
OUT=${OUT:-target/foxglove-acceptance}
rm -rf "$OUT" && mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)

cargo build --release --quiet
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
base="http://127.0.0.1:$port"
./target/release/formation-server --listen "127.0.0.1:$port" --recordings-dir "$OUT/recordings" >"$OUT/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "$base/healthz" >/dev/null && break; sleep 0.1; done

json() { python3 -c "import json,sys; d=json.load(sys.stdin); print($1)"; }
events_from_foxglove() {
    # The session's recorded events from the Foxglove client, as `kind detail` lines.
    local name
    name=$(curl -sf "$base/v1/sessions/$1" | json "d['recording']['file']")
    curl -sf -o "$OUT/snapshot.mcap" "$base/v1/recordings/$name"
    python3 - "$OUT/snapshot.mcap" <<'PY'
import json, sys
from mcap.reader import make_reader
for _, _, m in make_reader(open(sys.argv[1], "rb")).iter_messages(topics=["/events"]):
    e = json.loads(m.data)
    if e["source"] == "foxglove":
        print(e["kind"], e["detail"])
PY
}

echo "== 1. live: Teleop, Parameters, 3D publish"
before=$(curl -sf "$base/v1/sessions/1/leader" | json "d['position']")
"$CHECK" --ws "ws://127.0.0.1:$port/v1/sessions/1/foxglove" --out "$OUT/live" \
    --teleop /cmd_vel --set-param /gains/k_vl=0.02 --publish-3d \
    --plot /metrics.formation_error_max --plot /metrics.min_clearance | tail -4
events_from_foxglove 1 >"$OUT/live-events.txt"
grep -q '^leader_mode .*"mode":"twist"' "$OUT/live-events.txt" || { echo "Teleop did not reach the leader"; exit 1; }
grep -q '^leader_mode .*"mode":"hold"' "$OUT/live-events.txt" || { echo "the teleop dead-man did not stop the leader"; exit 1; }
grep -q '^settings .*"k_vl":0.02' "$OUT/live-events.txt" || { echo "the parameter set in Studio did not change the gain"; exit 1; }
grep -q '^obstacle_added ' "$OUT/live-events.txt" || { echo "the 3D panel's point added no obstacle"; exit 1; }
grep -q '^leader_mode .*"mode":"go_to"' "$OUT/live-events.txt" || { echo "the 3D panel's goal pose did not send the leader"; exit 1; }
after=$(curl -sf "$base/v1/sessions/1/leader" | json "d['position']")
echo "leader before $before, after $after; the session's Foxglove events:"
cut -c1-160 "$OUT/live-events.txt" | sort | uniq -c | sort -rn | head

echo "== 2. a running session's recording (the Fig. 6 diamond at 10x), by URL from the server"
id=$(curl -sf -X POST "$base/v1/sessions" -H 'content-type: application/json' \
    -d '{"preset": "paper-fig6-diamond", "real_time_factor": 10}' | json "d['id']")
sleep 6
name=$(curl -sf "$base/v1/sessions/$id" | json "d['recording']['file']")
[ -f "$OUT/recordings/$name" ] && { echo "the recording was already finished"; exit 1; }
"$CHECK" --url "$base/v1/recordings/$name" --out "$OUT/running" \
    --plot /metrics.formation_error_max --plot /metrics.formation_error_rms | tail -3

echo "== 3. the same recording finished, by URL and as a file"
curl -sf -X DELETE "$base/v1/sessions/$id" >/dev/null
for _ in $(seq 100); do [ -f "$OUT/recordings/$name" ] && break; sleep 0.1; done
"$CHECK" --url "$base/v1/recordings/$name" --out "$OUT/finished-url" \
    --plot /metrics.formation_error_max --plot /metrics.formation_error_rms | tail -3
"$CHECK" --mcap "$OUT/recordings/$name" --out "$OUT/finished-file" \
    --plot /metrics.formation_error_max --plot /metrics.formation_error_rms | tail -3
echo "all passed; screenshots in $OUT/*/screenshot.png"
