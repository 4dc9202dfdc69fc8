#!/usr/bin/env bash
# The replay tests alone (replay, and resuming a stopped one); extra arguments go to cargo test.
set -euo pipefail
cd "$(dirname "$0")/../.."
. tests/replay/venv.sh
exec cargo test --test replay --test replay_resume "$@"
