#!/usr/bin/env bash
# LIBERO closed loop, smoke-sized: scripts/libero-setup.sh (the --lean profile unless
# LIBERO_PROFILE=full), a tiny random PI0 checkpoint with LIBERO's features (`make-tiny`,
# `--libero` when the binary has it) and a random critic, `vla-attc serve` on 127.0.0.1:0,
# then `python -m vla_attc_client.eval_libero` on one LIBERO-10 task, one episode, a step cap,
# in NEVER, AUTO and ALWAYS, with --json and --video. Checks: exit 0, the report has every
# field, each episode ran to its cap without error, the deliberation rates are NEVER 0 and
# ALWAYS 1, one MP4 per episode. Random weights: success 0 is expected; the harness is what
# is tested. First, tests/test_libero_golden.py in the venv (the mapping vs LeRobot's recorded
# outputs, no torch needed); with the full profile it also runs tests/test_libero_mapping.py
# (LeRobot's wrapper vs ours, live).
#
#   scripts/libero-smoke.sh
#   LIBERO_VENV=DIR        the venv (default ~/.cache/vla-attc/libero-<profile>: kept between
#                          runs, so a second run skips the install)
#   VLA_ATTC_BIN=PATH      the server binary (default target/debug/vla-attc; built when missing)
#   SMOKE_STEPS=N          the step cap (default 10), SMOKE_SIZE=PX the render size (default 64)
#   SMOKE_KEEP=DIR         keep the report (report.json), the videos and the server log there
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
start=$SECONDS
profile="${LIBERO_PROFILE:-lean}"
venv="${LIBERO_VENV:-$HOME/.cache/vla-attc/libero-$profile}"
bin="${VLA_ATTC_BIN:-${CARGO_TARGET_DIR:-target}/debug/vla-attc}"
steps="${SMOKE_STEPS:-10}"
size="${SMOKE_SIZE:-64}"
replan=5
work="$(mktemp -d)"
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
  if [ -n "${SMOKE_KEEP:-}" ]; then
    mkdir -p "$SMOKE_KEEP"
    cp -r "$work/report.json" "$work/videos" "$work/serve.log" "$SMOKE_KEEP"/ 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT
phase() { echo "== libero-smoke: $* ($((SECONDS - start)) s in)"; }

phase "setup ($profile profile) into $venv"
t=$SECONDS
if [ "$profile" = full ]; then bash scripts/libero-setup.sh "$venv"; else bash scripts/libero-setup.sh --lean "$venv"; fi
setup_s=$((SECONDS - t))

phase "tests/test_libero_golden.py (the mapping vs LeRobot 0.6.1's recorded outputs, numpy only)"
# In the venv eval_libero runs in (the lean profile has no pytest: the file runs itself);
# ~2 s, before the eval so a wrong mapping fails fast.
(cd "$work" && "$venv/bin/python" "$repo/clients/python/tests/test_libero_golden.py")

phase "server binary"
if [ ! -x "$bin" ]; then cargo build --bin vla-attc; fi
# a copy: the build may replace the binary while the smoke runs
cp "$bin" "$work/vla-attc"

phase "tiny PI0 checkpoint with LIBERO's features and a random critic"
libero_flag=""
if "$work/vla-attc" make-tiny --help 2>/dev/null | grep -q -- '--libero'; then libero_flag="--libero"; fi
"$work/vla-attc" make-tiny --kind pi0 --preset tiny --seed 1 $libero_flag --out "$work/ckpt" >/dev/null
"$work/vla-attc" make-tiny --random-critic --model "$work/ckpt" --seed 2 --out "$work/critic" >/dev/null
[ -n "$libero_flag" ] || echo "(make-tiny has no --libero yet: the tiny checkpoint's cameras are mapped by position)"

phase "serve"
log="$work/serve.log"
"$work/vla-attc" serve --listen 127.0.0.1:0 --metrics-listen off --model "$work/ckpt" --critic "$work/critic" \
  --default-threshold 0.5 >"$log" 2>&1 &
server_pid=$!
strip() { sed -e 's/\x1b\[[0-9;]*m//g' "$log"; }
addr=""
for _ in $(seq 1 600); do
  addr="$(strip | grep -E 'listening on [0-9.:]+' | grep -vE 'openpi|metrics' | grep -oE 'listening on [0-9.:]+' | head -1 | awk '{print $3}' || true)"
  if [ -n "$addr" ] && strip | grep -qE '\bserving$'; then break; fi
  if ! kill -0 "$server_pid" 2>/dev/null; then cat "$log"; echo "libero-smoke: the server exited" >&2; exit 1; fi
  sleep 0.2
done
if [ -z "$addr" ] || ! strip | grep -qE '\bserving$'; then cat "$log"; echo "libero-smoke: the server never got ready" >&2; exit 1; fi
echo "serving on $addr"

phase "eval_libero: libero_10 task 0, 1 episode, cap $steps steps, ${size} px, NEVER / AUTO / ALWAYS"
t=$SECONDS
set +e
timeout 600 "$venv/bin/python" -m vla_attc_client.eval_libero --target "$addr" --suite libero_10 --tasks 0 \
  --episodes 1 --envs 1 --max-steps "$steps" --replan-every "$replan" --image-size "$size" --soft-reset \
  --modes never,auto,always --num-candidates 4 --seed 7 --json "$work/report.json" --video "$work/videos"
rc=$?
set -e
eval_s=$((SECONDS - t))
if [ "$rc" -ne 0 ]; then tail -20 "$log"; echo "libero-smoke: eval_libero exited $rc" >&2; exit 1; fi

phase "check the report"
"$venv/bin/python" - "$work/report.json" "$work/videos" "$steps" "$replan" <<'PY'
import json, math, sys
from pathlib import Path

report, videos, steps, replan = json.load(open(sys.argv[1])), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
problems = []
def need(cond, what):
    if not cond:
        problems.append(what)

for key in ("suite", "target", "partial", "settings", "model", "tasks", "success_rate", "modes", "episodes"):
    need(key in report, f"report.{key} missing")
need(report.get("partial") is False, "the report is partial")
need(report["suite"] == "libero_10" and [t["task_id"] for t in report["tasks"]] == [0], "suite / tasks")
mode_keys = ("episodes", "successes", "success_rate", "per_task", "policy_calls", "deliberations",
             "deliberation_rate", "env_steps", "wall_s", "policy_calls_per_s", "actions_per_s", "per_env",
             "latency_ms", "server_ms", "uncertainty", "time_s", "sim_share", "policy_share", "server_share",
             "errors", "interrupted", "retries")
calls = math.ceil(steps / replan)
for mode in ("never", "auto", "always"):
    r = report["modes"].get(mode)
    if r is None:
        problems.append(f"mode {mode} missing")
        continue
    for k in mode_keys:
        need(k in r and r[k] is not None, f"{mode}.{k} missing or null")
    need(r["episodes"] == 1 and r["errors"] == 0 and r["interrupted"] == 0, f"{mode}: episodes/errors {r['episodes']}/{r['errors']}")
    need(r["env_steps"] == steps, f"{mode}: {r['env_steps']} env steps, the cap is {steps}")
    need(r["policy_calls"] == calls, f"{mode}: {r['policy_calls']} policy calls, expected {calls}")
    for k in ("p50", "p99"):
        need(r["latency_ms"].get(k) is not None and r["server_ms"].get(k) is not None, f"{mode}: latency {k}")
    for k in ("policy_calls_per_s", "actions_per_s"):
        need(r["per_env"].get(k) is not None, f"{mode}: per_env.{k}")
    need(len(r["per_task"]) == 1 and r["per_task"][0]["episodes"] == 1, f"{mode}: per_task")
    need(mode in report["success_rate"], f"success_rate.{mode}")
need(report["modes"]["never"]["deliberation_rate"] == 0.0, "NEVER deliberated")
need(report["modes"]["always"]["deliberation_rate"] == 1.0, "ALWAYS did not always deliberate")
eps = report["episodes"]
need(len(eps) == 3, f"{len(eps)} episode records, expected 3")
for e in eps:
    need(e["error"] is None and not e["interrupted"], f"{e['mode']}: error {e['error']}")
    need(e["steps"] == steps, f"{e['mode']}: ran {e['steps']} steps, not to its cap {steps}")
    v = e.get("video")
    need(v is not None and Path(v).is_file() and Path(v).stat().st_size > 1000, f"{e['mode']}: video {v}")
need(len(list(videos.glob("*/*.mp4"))) == 3, "one MP4 per episode")
if problems:
    print("libero-smoke: report problems:\n  " + "\n  ".join(problems), file=sys.stderr)
    sys.exit(1)
m = report["modes"]
print("libero-smoke: report OK: " + "; ".join(
    f"{k} {v['env_steps']} steps, {v['policy_calls']} calls, delib {v['deliberation_rate']:.0%}, "
    f"Act p50 {v['latency_ms']['p50']:.0f} ms, sim {v['sim_share']:.0%}" for k, v in m.items()))
PY

if "$venv/bin/python" -c 'import lerobot, pytest' >/dev/null 2>&1; then
  phase "tests/test_libero_mapping.py (LeRobot's LIBERO wrapper vs vla_attc_client.libero_env)"
  (cd "$work" && "$venv/bin/python" -m pytest -p no:cacheprovider -q --rootdir "$repo/clients/python" \
    "$repo/clients/python/tests/test_libero_mapping.py")
fi
phase "done: setup ${setup_s} s, eval ${eval_s} s, total $((SECONDS - start)) s"
