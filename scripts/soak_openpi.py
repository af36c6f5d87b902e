"""One openpi-client robot for scripts/soak.sh: infers LIBERO-shaped 32x32 observations in a
closed loop through openpi's own `WebsocketClientPolicy` until the server goes away, then
writes a JSON line: answers, in-band errors, the answer times, and when the last request
was sent and what it got (an answer, an error frame, or the connection closing under it),
so the soak can tell a step in flight at the SIGTERM from one sent after it.

    python scripts/soak_openpi.py --uri 'ws://127.0.0.1:8000/?mode=auto' --out FILE
"""

import argparse
import json
import time

import numpy as np
from openpi_client import websocket_client_policy
from websockets.exceptions import ConnectionClosed

SIDE = 32


def observation(k: int) -> dict:
    i = np.arange(SIDE * SIDE * 3)
    img = lambda c: ((i * 7 + c * 31 + k * 13) % 256).astype(np.uint8).reshape(SIDE, SIDE, 3)
    return {
        "observation/image": img(0),
        "observation/wrist_image": img(1),
        "observation/state": np.linspace(-0.5, 0.5, 8).astype(np.float32),
        "prompt": "pick up the red cube",
        "seed": k,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--uri", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    policy = websocket_client_policy.WebsocketClientPolicy(host=args.uri)
    answers, errors, times, last = 0, {}, [], "none"
    k = 0
    while True:
        sent = time.time()
        try:
            out = policy.infer(observation(k))
        except ConnectionClosed as e:
            last = f"closed: {type(e).__name__}: {str(e)[:120]}"
            break
        except Exception as e:  # an error frame (openpi-client raises it as an exception)
            msg = str(e)
            errors[msg[:80]] = errors.get(msg[:80], 0) + 1
            last = f"error: {msg[:120]}"
            if "server shutting down" in msg:
                break
            continue
        answers += 1
        times.append(time.time())
        last = "answer"
        assert out["actions"].ndim == 2, out["actions"].shape
        k += 1
    with open(args.out, "w") as f:
        json.dump({"uri": args.uri, "answers": answers, "errors": errors, "times": times, "last": last,
                   "last_sent": sent}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
