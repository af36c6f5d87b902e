"""``python -m vla_attc_client.example --target HOST:PORT``: see ``examples/robot_loop.py``."""

import sys

from .examples.robot_loop import main

if __name__ == "__main__":
    sys.exit(main())
