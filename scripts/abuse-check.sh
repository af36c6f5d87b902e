#!/usr/bin/env bash
# The adversarial check of docs/API.md#memory-per-request at length: tests/abuse.rs (which
# `cargo test` and so .ci/run run in its short version, ~2 s an attack) against a release
# `vla-attc serve`, each attack for SECONDS (default 10), with a NEVER robot beside it.
# Prints the table for the notes: per attack the robot's p99 against its baseline, the
# server's peak RSS against its baseline, alive and healthy. Fails when the server died,
# stopped being SERVING, or passed baseline + 300 MB.
#
#   scripts/abuse-check.sh [SECONDS]        # e.g. 10
#   VLA_ATTC_ABUSE_ONLY=openpi scripts/abuse-check.sh 5   # only the attacks naming openpi
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-10}"
cargo build --release --bin vla-attc
VLA_ATTC_ABUSE_BIN="$PWD/target/release/vla-attc" VLA_ATTC_ABUSE_SECONDS="$seconds" \
  cargo test --test abuse -- --nocapture --test-threads 1
