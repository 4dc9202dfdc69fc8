#!/usr/bin/env bash
# Every test of the project: the Rust suites (golden parity with the PyTorch reference,
# the gated VLA-Cache engine, bad input, preprocessing).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --all-targets
