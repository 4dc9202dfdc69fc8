#!/usr/bin/env bash
# The replay tests alone; extra arguments go to cargo test.
set -euo pipefail
cd "$(dirname "$0")/../.."
. tests/replay/venv.sh
exec cargo test --test replay "$@"
