"""The packaged example runs against the demo server (as the README tells users to)."""

from __future__ import annotations

import subprocess
import sys


def test_robot_loop_example(demo_server) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "vla_attc_client.example", "--target", demo_server.addr, "--steps", "15", "--hz", "30", "--num-candidates", "2", "--num-steps", "2"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd="/",
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Act never" in out.stdout and "Act always" in out.stdout
    assert "session: 15 steps" in out.stdout
    assert "errors 0" in out.stdout, out.stdout
