#!/usr/bin/env bash
# Checks `vla-attc serve --openpi-listen` with openpi's own Python client (openpi-client
# from PyPI): starts the debug binary on the tiny LeRobot fixture with gRPC and openpi on
# free ports and NO calibration or threshold flags (the default clutch is then NEVER), gets
# the gRPC Act actions for a fixed seed and observation, then runs
# tests/openpi_client_check.py, which infers the same observation through
# WebsocketClientPolicy with default settings and compares. Then the same with
# --auth-token-file: a client without a key is refused, one with api_key=<token> is served.
#
#   scripts/openpi-client-check.sh        (VENV=DIR reuses a virtual environment)
set -euo pipefail
cd "$(dirname "$0")/.."

target="${CARGO_TARGET_DIR:-target}"
venv="${VENV:-$target/openpi-client-venv}"
work="$(mktemp -d)"
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
  rm -rf "$work"
}
trap cleanup EXIT

echo "== venv with openpi-client ($venv)"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q --disable-pip-version-check openpi-client typing_extensions

echo "== build"
cargo build --bin vla-attc
cargo build --example grpc_act

# serve_openpi LOG [FLAGS...]: starts the server; sets server_pid, grpc_addr, openpi_addr.
serve_openpi() {
  log="$1"; shift
  "$target/debug/vla-attc" serve --listen 127.0.0.1:0 --metrics-listen off \
    --openpi-listen 127.0.0.1:0 --model tests/fixtures/lerobot/tiny_pi0 "$@" >"$log" 2>&1 &
  server_pid=$!
  strip() { sed -e 's/\x1b\[[0-9;]*m//g' "$log"; }
  openpi_addr=""
  grpc_addr=""
  for _ in $(seq 1 600); do
    openpi_addr="$(strip | grep -oE 'openpi listening on [0-9.:]+' | head -1 | awk '{print $4}' || true)"
    grpc_addr="$(strip | grep -E 'listening on [0-9.:]+' | grep -vE 'openpi|metrics' | grep -oE 'listening on [0-9.:]+' | head -1 | awk '{print $3}' || true)"
    if [ -n "$openpi_addr" ] && [ -n "$grpc_addr" ] && strip | grep -qE '\bserving$'; then break; fi
    if ! kill -0 "$server_pid" 2>/dev/null; then cat "$log"; echo "the server exited" >&2; exit 1; fi
    sleep 0.5
  done
  if [ -z "$openpi_addr" ] || ! strip | grep -qE '\bserving$'; then cat "$log"; echo "the server never got ready" >&2; exit 1; fi
  echo "gRPC on $grpc_addr, openpi on $openpi_addr"
}
stop_server() {
  kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; server_pid=""
}

echo "== serve (the tiny LeRobot fixture tests/fixtures/lerobot/tiny_pi0) with --openpi-listen, no calibration"
serve_openpi "$work/serve.log"
grep -q 'the default clutch is NEVER' "$work/serve.log" || { cat "$work/serve.log"; echo "no warning about the NEVER default" >&2; exit 1; }
"$venv/bin/python" - "$openpi_addr" <<'PY'
import sys, urllib.request
with urllib.request.urlopen(f"http://{sys.argv[1]}/healthz", timeout=10) as r:
    assert r.status == 200, r.status
    print("GET /healthz:", r.status, r.read().decode().strip())
PY

echo "== gRPC Act with seed 5 (server default clutch)"
"$target/debug/examples/grpc_act" "http://$grpc_addr" 5 > "$work/act.json"

echo "== openpi-client WebsocketClientPolicy, default settings"
"$venv/bin/python" tests/openpi_client_check.py --host "${openpi_addr%:*}" --port "${openpi_addr##*:}" \
  --seed 5 --expect "$work/act.json"
stop_server

echo "== serve with --auth-token-file: no key refused, the right api_key served"
printf 'robot-a s3cret-token\n' > "$work/tokens"
serve_openpi "$work/serve-auth.log" --auth-token-file "$work/tokens"
"$venv/bin/python" tests/openpi_client_check.py --host "${openpi_addr%:*}" --port "${openpi_addr##*:}" \
  --expect-refused
"$venv/bin/python" tests/openpi_client_check.py --host "${openpi_addr%:*}" --port "${openpi_addr##*:}" \
  --api-key wrong-token --expect-refused
"$venv/bin/python" tests/openpi_client_check.py --host "${openpi_addr%:*}" --port "${openpi_addr##*:}" \
  --api-key s3cret-token --seed 5 --expect "$work/act.json"
stop_server
