#!/usr/bin/env bash
# The replay tests with the real rosbags library: makes a venv ($REPLAY_VENV, default
# .venv-replay) with rosbags, numpy and pillow, then runs `cargo test --test replay`.
# Extra arguments go to cargo test.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cd "$ROOT"
export REPLAY_VENV=${REPLAY_VENV:-$ROOT/.venv-replay}
if [ ! -x "$REPLAY_VENV/bin/python" ]; then
    python3 -m venv "$REPLAY_VENV"
fi
"$REPLAY_VENV/bin/pip" install --quiet --disable-pip-version-check "rosbags==0.11.9" numpy pillow
export REPLAY_REQUIRE_VENV=1
exec cargo test --test replay "$@"
