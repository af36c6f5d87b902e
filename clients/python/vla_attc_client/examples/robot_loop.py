"""The README example against a running ``vla-attc serve``: one Act per clutch mode, then a
robot loop on a Control session at ``--hz`` with a synthetic camera and state.

    vla-attc serve --listen 127.0.0.1:50051 &          # the embedded demo model
    python -m vla_attc_client.examples.robot_loop --target 127.0.0.1:50051
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Optional

import numpy as np

from vla_attc_client import ModelInfo, PolicyClient, PolicyError


def synthetic_observation(info: ModelInfo, step: int, task: str) -> dict[str, Any]:
    """A LeRobot-style observation for ``info``'s cameras and state (a moving gradient)."""
    size = info.image_size or 224
    yy, xx = np.mgrid[0:size, 0:size]
    obs: dict[str, Any] = {}
    for k, camera in enumerate(info.cameras):
        img = np.stack([(xx + 7 * step) % 256, (yy + 13 * k) % 256, (xx + yy) % 256], axis=-1)
        obs[f"observation.images.{camera}"] = img.astype(np.uint8)  # HWC uint8 RGB
    obs["observation.state"] = (0.1 * np.sin(0.1 * step + np.arange(info.state_dim))).astype(np.float32)
    obs["task"] = task
    return obs


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", default="localhost:50051", help="HOST:PORT of vla-attc serve")
    ap.add_argument("--token", default=None, help="bearer token (serve --auth-token-file)")
    ap.add_argument("--tls-ca", default=None, help="PEM of the CA of the server's certificate")
    ap.add_argument("--task", default="pick up the red cube")
    ap.add_argument("--hz", type=float, default=10.0, help="control rate of the loop")
    ap.add_argument("--steps", type=int, default=30, help="control steps of the session loop")
    ap.add_argument("--mode", default="auto", choices=["auto", "never", "always"])
    ap.add_argument("--num-candidates", type=int, default=None)
    ap.add_argument("--num-steps", type=int, default=None, help="Euler steps (else the model's)")
    ap.add_argument("--threshold", type=float, default=None, help="uncertainty threshold (else the server's)")
    ap.add_argument("--seed", type=int, default=None)
    args = ap.parse_args(argv)

    client = PolicyClient(args.target, token=args.token, tls_ca=args.tls_ca)
    client.wait_ready(timeout=120)
    info = client.info()
    print(
        f"{args.target}: {info.model_type}, cameras {list(info.cameras)}, state_dim {info.state_dim}, "
        f"action_dim {info.action_dim}, horizon {info.horizon}, critic {info.critic_loaded}, "
        f"calibration {info.calibration_loaded}"
    )

    obs = synthetic_observation(info, 0, args.task)
    for mode in ("never", "auto", "always"):
        try:
            r = client.act(obs, mode=mode, num_candidates=args.num_candidates, seed=args.seed,
                           threshold=args.threshold, num_steps=args.num_steps, timeout=120)
        except PolicyError as e:
            print(f"Act {mode:6}: {e}")
            continue
        d = r.deliberation
        print(
            f"Act {mode:6}: actions {r.actions.shape} {r.actions.dtype}, first {np.round(r.actions[0], 3)}, "
            f"deliberated {d.triggered} (uncertainty {d.uncertainty:.4f}, threshold {d.threshold:.4f}, "
            f"{d.candidates} candidates, winner {d.winner}), {r.timing.total_us / 1e3:.1f} ms"
        )

    period = 1.0 / args.hz
    executed = 0
    with client.session(control_hz=args.hz, mode=args.mode, num_candidates=args.num_candidates,
                        threshold=args.threshold, num_steps=args.num_steps, seed=args.seed) as s:
        start = time.monotonic()
        for step in range(args.steps):
            s.observe(synthetic_observation(info, step, args.task))  # never blocks
            action = s.next_action()  # None until the first answer, or when the queue ran dry
            if action is not None:
                executed += 1  # robot.send_action(action) goes here
            time.sleep(max(0.0, start + (step + 1) * period - time.monotonic()))
        s.wait(timeout=60)
        st = s.stats()
    print(
        f"session: {args.steps} steps at {args.hz:g} Hz, {executed} actions executed; answered {st.answered}, "
        f"superseded {st.superseded}, dropped {st.dropped}, errors {st.errors}, reconnects {st.reconnects}, "
        f"latency p50 {st.latency_p50_ms:.1f} ms p99 {st.latency_p99_ms:.1f} ms, "
        f"deliberation rate {st.deliberation_rate:.2f}"
    )
    client.close()
    return 0 if st.answered > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
