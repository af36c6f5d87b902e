#!/usr/bin/env bash
# Scale-out check (deploy/README.md, "Scale-out behind a gRPC proxy"): three `vla-attc serve`
# replicas on loopback behind Debian's nginx (grpc_pass, keepalive_requests high), the load
# tester through nginx, one replica killed with SIGKILL mid-run. It passes when
#   - sent = answered + superseded + errors, for the run and for every robot;
#   - the robots of the killed replica reconnected (through nginx, to the others) and every
#     robot was answered after the kill;
#   - errors happened only on robots whose stream broke, within a few seconds of the kill.
#
#   scripts/scale-out-check.sh          (needs nginx: apt-get install nginx-light)
set -euo pipefail
cd "$(dirname "$0")/.."

target="${CARGO_TARGET_DIR:-target}"
bin="$target/debug/vla-attc"
work="$(mktemp -d)"
pids=()
cleanup() {
  if [ -f "$work/nginx.pid" ]; then kill "$(cat "$work/nginx.pid")" 2>/dev/null || true; fi
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

nginx_bin="$(command -v nginx || true)"
[ -n "$nginx_bin" ] || nginx_bin=/usr/sbin/nginx
[ -x "$nginx_bin" ] || { echo "nginx is required (apt-get install nginx-light)" >&2; exit 1; }

echo "== build"
cargo build --bin vla-attc

strip() { sed -e 's/\x1b\[[0-9;]*m//g' "$1"; }
echo "== three replicas (the demo model: random weights, random critic, start-up calibration)"
ports=()
metrics=()
for i in 0 1 2; do
  log="$work/replica$i.log"
  "$bin" serve --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 --shutdown-grace 2 >"$log" 2>&1 &
  pids+=("$!")
done
for i in 0 1 2; do
  log="$work/replica$i.log"
  for _ in $(seq 1 600); do
    if strip "$log" | grep -qE '\bserving$'; then break; fi
    if ! kill -0 "${pids[$i]}" 2>/dev/null; then cat "$log"; echo "replica $i exited" >&2; exit 1; fi
    sleep 0.5
  done
  strip "$log" | grep -qE '\bserving$' || { cat "$log"; echo "replica $i never got ready" >&2; exit 1; }
  ports+=("$(strip "$log" | grep -E 'listening on' | grep -vE 'metrics|openpi' | grep -oE '127\.0\.0\.1:[0-9]+' | head -1)")
  metrics+=("$(strip "$log" | grep -E 'metrics listening on' | grep -oE '127\.0\.0\.1:[0-9]+' | head -1)")
  echo "replica $i: gRPC ${ports[$i]}, metrics ${metrics[$i]}, pid ${pids[$i]}"
done

echo "== nginx in front (grpc_pass to the three)"
proxy_port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
mkdir -p "$work/tmp"
cat >"$work/nginx.conf" <<NGINX
worker_processes 1;
pid $work/nginx.pid;
error_log $work/nginx-error.log warn;
events { worker_connections 1024; }
http {
  access_log $work/nginx-access.log;
  client_body_temp_path $work/tmp/body;
  proxy_temp_path $work/tmp/proxy;
  fastcgi_temp_path $work/tmp/fastcgi;
  uwsgi_temp_path $work/tmp/uwsgi;
  scgi_temp_path $work/tmp/scgi;
  upstream vla_attc {
    server ${ports[0]} max_fails=1 fail_timeout=30s;
    server ${ports[1]} max_fails=1 fail_timeout=30s;
    server ${ports[2]} max_fails=1 fail_timeout=30s;
  }
  server {
    listen 127.0.0.1:$proxy_port http2;
    # One robot keeps one HTTP/2 connection for many streams and steps.
    keepalive_requests 1000000;
    keepalive_timeout 1h;
    client_max_body_size 0;
    client_body_timeout 1h;
    location / {
      grpc_pass grpc://vla_attc;
      grpc_read_timeout 1h;
      grpc_send_timeout 1h;
      # A stream whose replica refuses the connection goes to the next one.
      grpc_next_upstream error timeout;
    }
  }
}
NGINX
"$nginx_bin" -t -c "$work/nginx.conf" -p "$work" 2>&1 | tail -1
"$nginx_bin" -c "$work/nginx.conf" -p "$work"
echo "nginx on 127.0.0.1:$proxy_port"

echo "== loadtest through nginx; replica 0 is killed (SIGKILL) after 6 s"
duration=16
kill_after=6
"$bin" loadtest --target "http://127.0.0.1:$proxy_port" --robots 6 --hz 5 --duration "$duration" \
  --mode auto --live-interval 2 --per-robot --json "$work/report.json" >"$work/loadtest.out" 2>"$work/loadtest.err" &
lt_pid=$!
start="$(date +%s.%N)"
sleep "$kill_after"
kill -9 "${pids[0]}"
killed_at="$(python3 -c "import sys; print(float(sys.argv[1]) - float(sys.argv[2]))" "$(date +%s.%N)" "$start")"
echo "killed replica 0 at ${killed_at}s"
acts_at_kill=()
for i in 1 2; do
  acts_at_kill+=("$(python3 - "${metrics[$i]}" <<'PY'
import sys, urllib.request
body = urllib.request.urlopen(f"http://{sys.argv[1]}/metrics", timeout=10).read().decode()
print(sum(float(l.rsplit(" ", 1)[1]) for l in body.splitlines() if l.startswith("vla_attc_acts_total{")))
PY
)")
done
if ! wait "$lt_pid"; then cat "$work/loadtest.err" "$work/loadtest.out"; echo "loadtest failed" >&2; exit 1; fi
cat "$work/loadtest.err" "$work/loadtest.out"

echo "== check the report"
python3 - "$work/report.json" "$killed_at" "${metrics[1]}" "${metrics[2]}" "${acts_at_kill[@]}" <<'PY'
import json, sys, urllib.request
report = json.load(open(sys.argv[1]))
killed_at = float(sys.argv[2])
run = report["runs"][0]
problems = []
def check(ok, what):
    if not ok:
        problems.append(what)
check(run["sent"] == run["answered"] + run["superseded"] + run["errors"],
      f"sent {run['sent']} != answered {run['answered']} + superseded {run['superseded']} + errors {run['errors']}")
for r in run["per_robot"]:
    check(r["sent"] == r["answered"] + r["superseded"] + r["errors"], f"robot {r['robot']}: counts do not add up")
    check(r["errors"] == 0 or r["reconnects"] >= 1,
          f"robot {r['robot']} lost {r['errors']} observations without its stream breaking")
    check(r["answered"] > 0, f"robot {r['robot']} was never answered")
reconnected = [r for r in run["per_robot"] if r["reconnects"] >= 1]
check(len(reconnected) >= 1, "no robot reconnected: none was on the killed replica?")
check(len(reconnected) <= 4, f"{len(reconnected)} robots reconnected: more than the killed replica's share")
window = run["error_window_s"]
if window is not None:
    first, last = window
    # The report's clock starts after GetInfo, a little after the script's.
    check(first >= killed_at - 2.0, f"an error at {first:.2f}s, before the kill at {killed_at:.2f}s")
    check(last - first <= 5.0, f"errors spread over {first:.2f}..{last:.2f}s: more than a reconnect window")
# The survivors went on serving after the kill (the reconnected robots included).
after = []
for addr, before in zip(sys.argv[3:5], sys.argv[5:7]):
    body = urllib.request.urlopen(f"http://{addr}/metrics", timeout=10).read().decode()
    now = sum(float(l.rsplit(" ", 1)[1]) for l in body.splitlines() if l.startswith("vla_attc_acts_total{"))
    after.append(now - float(before))
check(sum(after) >= 10, f"the surviving replicas served only {after} steps after the kill")
print(f"robots {run['robots']}: sent {run['sent']} answered {run['answered']} superseded {run['superseded']} "
      f"errors {run['errors']} {run['errors_by_code']} broken streams/connects {run['stream_errors_by_code']} "
      f"reconnects {run['reconnects']} (robots {[r['robot'] for r in reconnected]}), error window {window}, "
      f"steps served by the survivors after the kill {after}")
if problems:
    print("FAILED:\n  " + "\n  ".join(problems))
    sys.exit(1)
print("scale-out check passed")
PY
