"""Runnable examples: ``python -m vla_attc_client.examples.robot_loop --target HOST:PORT``."""
