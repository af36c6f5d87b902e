"""Checks `vla-attc serve --openpi-listen` with openpi's own client.

Connects with `openpi_client.websocket_client_policy.WebsocketClientPolicy`, reads the
metadata, infers a LIBERO-shaped observation and checks the actions' shape; with
`--expect FILE` (JSON: {"horizon", "action_dim", "values": [...]}) or `--expect-values`
it also checks that the actions equal those (gRPC Act with the same seed and images).

The observation is the one `examples/grpc_act.rs` sends over gRPC:
32x32 images with pixel i of camera c = (i*7 + c*31 + k*13) % 256, a fixed 8-dim state,
the prompt "pick up the red cube".

    python tests/openpi_client_check.py --host 127.0.0.1 --port 8000 --seed 5 --expect act.json
"""

import argparse
import json
import sys

import numpy as np
from openpi_client import websocket_client_policy

SIDE = 32
STATE = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.6, 0.7, 1.0], dtype=np.float32)
PROMPT = "pick up the red cube"


def pixels(k: int, cam: int) -> np.ndarray:
    i = np.arange(SIDE * SIDE * 3)
    return ((i * 7 + cam * 31 + k * 13) % 256).astype(np.uint8).reshape(SIDE, SIDE, 3)


def observation(k: int, seed: int) -> dict:
    return {
        "observation/image": pixels(k, 0),
        "observation/wrist_image": pixels(k, 1),
        "observation/state": STATE,
        "prompt": PROMPT,
        "seed": seed,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1", help="host, or a ws:// URI with a query string")
    ap.add_argument("--port", type=int, default=None)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--frame", type=int, default=0, help="k of the observation's images")
    ap.add_argument("--expect", help="JSON file with the expected actions")
    ap.add_argument("--expect-values", help="comma-separated expected actions, row-major")
    ap.add_argument("--atol", type=float, default=0.0)
    ap.add_argument("--api-key", default=None, help="openpi-client's api_key (sent as Authorization: Api-Key)")
    ap.add_argument("--expect-refused", action="store_true", help="the connection must be refused (auth)")
    args = ap.parse_args()

    if args.expect_refused:
        try:
            websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
        except Exception as e:  # websockets' InvalidStatus: HTTP 401
            print(f"refused as expected: {type(e).__name__}: {e}")
            return 0
        print("FAIL: the server accepted a client without a valid key", file=sys.stderr)
        return 1

    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
    meta = client.get_server_metadata()
    print("metadata:", {k: meta[k] for k in ("model_type", "cameras", "action_dim", "horizon")})
    print("clutch:", meta["clutch"])
    horizon, dim = meta["horizon"], meta["action_dim"]

    result = client.infer(observation(args.frame, args.seed))
    actions = result["actions"]
    print(
        f"actions: shape={actions.shape} dtype={actions.dtype} "
        f"policy_timing={result['policy_timing']['infer_ms']:.1f} ms "
        f"server_timing={result['server_timing']['infer_ms']:.1f} ms "
        f"deliberation={result['deliberation']}"
    )
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.shape == (horizon, dim), (actions.shape, horizon, dim)

    # A second step reports the previous round trip, as openpi's server does.
    again = client.infer(observation(args.frame, args.seed))
    assert "prev_total_ms" in again["server_timing"], again["server_timing"]
    assert np.array_equal(again["actions"], actions), "same seed, same actions"

    expected = None
    if args.expect:
        with open(args.expect) as f:
            e = json.load(f)
        expected = np.array(e["values"], dtype=np.float32).reshape(e["horizon"], e["action_dim"])
    elif args.expect_values:
        expected = np.array([float(v) for v in args.expect_values.split(",")], dtype=np.float32)
        expected = expected.reshape(horizon, dim)
    if expected is not None:
        diff = float(np.max(np.abs(expected - actions)))
        print(f"max |openpi - gRPC Act| = {diff}")
        if diff > args.atol:
            print("FAIL: openpi actions differ from gRPC Act's", file=sys.stderr)
            return 1
    print("OK: openpi-client check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
