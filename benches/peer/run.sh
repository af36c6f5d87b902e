#!/usr/bin/env bash
# Ours and LeRobot's on the same checkpoint, interleaved in one sitting (ours, lerobot, ours,
# lerobot), side by side with each library's 1024^3 matmul as the yardstick:
#
#   benches/peer/run.sh DIR [ROUNDS]        e.g. DIR from make-tiny --kind smolvla --preset full
#   PY=/path/to/lerobot-venv/bin/python THREADS=2 benches/peer/run.sh DIR
#   FEATURES=openblas benches/peer/run.sh DIR     (ours on OpenBLAS: scripts/openblas.sh)
#
# Ours: benches/checkpoint.rs; LeRobot: benches/peer/lerobot_pi.py (PI0 / PI0.5) or
# benches/peer/lerobot_smolvla.py, by config.json's `type`; each case RUNS
# times after a warm-up, the median per round. Both on THREADS threads (RAYON_NUM_THREADS /
# torch.set_num_threads). Prints one table; the rounds' spread is each row's min..max.
set -euo pipefail
cd "$(dirname "$0")/../.."
dir="$1"; rounds="${2:-2}"
py="${PY:-python3}"; threads="${THREADS:-2}"; runs="${RUNS:-3}"; features="${FEATURES:-}"
out="$(mktemp -d)"; trap 'rm -rf "$out"' EXIT
case "$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["type"])' "$dir/config.json")" in
  pi0|pi05) peer=benches/peer/lerobot_pi.py ;;
  smolvla) peer=benches/peer/lerobot_smolvla.py ;;
  *) echo "$dir/config.json: no LeRobot peer for this type" >&2; exit 2 ;;
esac
cargo bench --features "$features" --bench checkpoint --no-run >/dev/null 2>&1
for r in $(seq "$rounds"); do
  echo "== round $r: ours" >&2
  RAYON_NUM_THREADS="$threads" VLA_ATTC_BENCH_MODEL="$dir" VLA_ATTC_BENCH_RUNS="$runs" \
    cargo bench --features "$features" --bench checkpoint 2>/dev/null | tail -1 >>"$out/ours.jsonl"
  echo "== round $r: lerobot" >&2
  HF_HUB_OFFLINE=1 "$py" "$peer" --model "$dir" --threads "$threads" --runs "$runs" \
    | tail -1 >>"$out/lerobot.jsonl"
done
python3 - "$out" <<'PY'
import json, statistics, sys
from pathlib import Path
out = Path(sys.argv[1])
rounds = lambda f: [json.loads(l) for l in (out / f).read_text().splitlines()]
med = lambda rs, k: [statistics.median(r[k]) for r in rs if k in r]
ours = {b: med(rounds("ours.jsonl"), f"{b}_ms") for b in ["matmul_1024", "prefill", "never", "sample_16"]}
ler = rounds("lerobot.jsonl")
lr = lambda k: med(ler, k)
span = lambda v: f"{statistics.mean(v):9.1f} ({min(v):.1f}..{max(v):.1f})" if v else "        -"
rows = [("matmul 1024^3", ours["matmul_1024"], lr("matmul_1024_ms")),
        ("prefill", ours["prefill"], lr("prefill_ms")),
        ("NEVER step (prefill + 1 chunk)", ours["never"], lr("never_ms")),
        ("16 candidates (ours: 1 prefill + 16 rows; lerobot: 16 rows)", [n + s for n, s in zip(ours["prefill"], ours["sample_16"])], lr("rows_16_ms"))]
print(f"{'ms, mean (min..max) over rounds':62} {'ours':>24} {'lerobot 0.6.1':>24}  ours/lerobot")
for name, o, l in rows:
    ratio = f"{statistics.mean(o) / statistics.mean(l):.2f}" if o and l else "-"
    print(f"{name:62} {span(o):>24} {span(l):>24}  {ratio}")
never = statistics.mean(ours["never"])
print(f"ours: 16 candidates / NEVER = {statistics.mean(rows[3][1]) / never:.2f}")
PY
