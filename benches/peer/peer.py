"""What the LeRobot peer scripts (lerobot_pi.py, lerobot_smolvla.py) share: the inputs of
the server's bench, the timing loop and the command line with its one JSON line of
milliseconds per run (the format benches/peer/run.sh reads)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def batch(raw: dict, rows: int) -> dict:
    """Every declared camera at its declared size, a zero state, 48 prompt tokens."""
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

    b = {}
    for k, f in raw["input_features"].items():
        if f["type"] == "VISUAL":
            b[k] = torch.rand((rows, *f["shape"]), generator=torch.Generator().manual_seed(0))
    b[OBS_STATE] = torch.zeros(rows, raw["input_features"]["observation.state"]["shape"][0])
    ids = torch.tensor([[4 + i % 200 for i in range(48)]] * rows)
    b[OBS_LANGUAGE_TOKENS] = ids
    b[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones_like(ids, dtype=torch.bool)
    return b


def timed(f, runs: int) -> list[float]:
    f()  # warm-up
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def main(doc: str, load, prefill) -> None:
    """`load(dir) -> (policy, config.json)`, `prefill(policy, batch)`: times them and
    `predict_action_chunk` on 1 and 16 rows, and torch's 1024^3 matmul."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--skip-16", action="store_true", help="leave out the 16-row case (slow on big models)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    t = time.perf_counter()
    policy, raw = load(a.model)
    load_s = time.perf_counter() - t
    one, many = batch(raw, 1), batch(raw, 16)
    x = torch.randn(1024, 1024)
    with torch.inference_mode():
        res = {
            "model": str(a.model), "threads": a.threads, "torch": torch.__version__, "load_s": round(load_s, 2),
            "matmul_1024_ms": timed(lambda: x @ x, 10),
            "prefill_ms": timed(lambda: prefill(policy, one), a.runs),
            "never_ms": timed(lambda: policy.predict_action_chunk(one), a.runs),
        }
        if not a.skip_16:
            res["rows_16_ms"] = timed(lambda: policy.predict_action_chunk(many), a.runs)
    print(json.dumps(res))
