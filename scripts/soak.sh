#!/usr/bin/env bash
# The mixed soak (docs/API.md#deadlines, docs/API.md#shutdown): a release `vla-attc serve` of the
# embedded demo model (its random critic and start-up calibration) with 16 gRPC Control
# robots (`loadtest --mix never=10,auto=4,always=2 --closed-loop`) and two openpi-client
# robots (NEVER and AUTO, scripts/soak_openpi.py) for SECONDS, then SIGTERM while all of
# them still send. Prints each front end's answers per second and robot by mode, the
# server's resident memory every 10 s, every error, and what the SIGTERM did to the steps
# in flight (answered, refused "not started", or lost).
#
#   scripts/soak.sh [SECONDS]        # default 480 (8 minutes)
#   VENV=DIR                         # a virtual environment with openpi-client to reuse
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-480}"
target="${CARGO_TARGET_DIR:-target}"
venv="${VENV:-$target/openpi-client-venv}"
work="$(mktemp -d)"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; rm -rf "$work"; }
trap cleanup EXIT

if [ ! -x "$venv/bin/python" ]; then python3 -m venv "$venv"; fi
"$venv/bin/pip" install -q --disable-pip-version-check openpi-client typing_extensions
cargo build --release --bin vla-attc
bin="$target/release/vla-attc"

"$bin" serve --listen 127.0.0.1:0 --openpi-listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 \
  >"$work/serve.log" 2>&1 &
server=$!
pids+=("$server")
strip() { sed -e 's/\x1b\[[0-9;]*m//g' "$work/serve.log"; }
for _ in $(seq 1 600); do
  if strip | grep -qE '\bserving$'; then break; fi
  kill -0 "$server" 2>/dev/null || { cat "$work/serve.log"; exit 1; }
  sleep 0.5
done
openpi="$(strip | grep -oE 'openpi listening on [0-9.:]+' | head -1 | awk '{print $4}')"
grpc="$(strip | grep -E 'listening on [0-9.:]+' | grep -vE 'openpi|metrics' | grep -oE 'listening on [0-9.:]+' | head -1 | awk '{print $3}')"
echo "serve pid $server: gRPC $grpc, openpi $openpi; soak ${seconds} s"

start=$(date +%s.%N)
# Still sending when the signal comes; the run ends 10 s after it.
"$bin" loadtest --target "$grpc" --mix never=10,auto=4,always=2 --closed-loop \
  --duration "$((seconds + 10))" --drain-timeout 5 --live-interval 0 --json "$work/grpc.json" \
  >"$work/loadtest.log" 2>&1 &
load=$!
pids+=("$load")
for mode in never auto; do
  "$venv/bin/python" scripts/soak_openpi.py --uri "ws://$openpi/?mode=$mode" \
    --out "$work/openpi-$mode.json" >"$work/openpi-$mode.log" 2>&1 &
  pids+=("$!")
done
echo "t (s)  RSS (MB)"
for ((t = 10; t <= seconds; t += 10)); do
  sleep 10
  echo "$t  $(awk '/VmRSS/{printf "%.0f", $2/1024}' /proc/$server/status)"
done
peak="$(awk '/VmHWM/{printf "%.0f", $2/1024}' /proc/$server/status)"
in_flight="$(curl -s "http://$(strip | grep -oE 'metrics listening on [0-9.:]+' | head -1 | awk '{print $4}')/metrics" | awk '/^vla_attc_requests_in_flight /{print $2}')"
term=$(date +%s.%N)
kill -TERM "$server"
code=0
wait "$server" || code=$?
echo "SIGTERM with $in_flight requests in flight: exit $code after $(awk -v a="$(date +%s.%N)" -v b="$term" 'BEGIN{printf "%.2f", a - b}') s; peak RSS $peak MB"
wait "$load" || true
for p in "${pids[@]:2}"; do wait "$p" || true; done
sed -e 's/\x1b\[[0-9;]*m//g' "$work/serve.log" | grep -E 'shutting down|drained|grace ran out' | tail -3
"$venv/bin/python" - "$work" "$seconds" "$start" "$term" <<'PY'
import json, sys
work, seconds, start, term = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
run = json.load(open(f"{work}/grpc.json"))["runs"][0]
span = term - start
print(f"\ngRPC Control robots ({span:.0f} s to the SIGTERM; rates over the whole run):")
print("| mode | robots | answered | per robot Hz | p50 ms | p99 ms |")
print("|---|---|---|---|---|---|")
for mode, m in run["by_mode"].items():
    lat = m["latency"]
    print(f"| {mode} | {m['robots']} | {m['answered']} | {m['achieved_hz'] / m['robots']:.3f} | {lat.get('p50_ms', 0):.0f} | {lat.get('p99_ms', 0):.0f} |")
print(f"gRPC errors by code: {run['errors_by_code']}, stream errors: {run['stream_errors_by_code']}, last messages: {run['last_error_message']}")
print("\nopenpi-client robots:")
print("| mode | answered | Hz | errors | last request: sent (s after the SIGTERM), got |")
print("|---|---|---|---|---|")
for mode in ["never", "auto"]:
    o = json.load(open(f"{work}/openpi-{mode}.json"))
    answered_after = sum(1 for t in o["times"] if t >= term)
    print(f"| {mode} | {o['answers']} ({answered_after} after the SIGTERM) | {o['answers'] / span:.3f} | {o['errors']} | {o['last_sent'] - term:+.3f} s, {o['last']} |")
PY
