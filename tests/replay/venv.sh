# Sourced: the venv with the real rosbags library that tests/replay.rs writes its bags with
# ($REPLAY_VENV, default .venv-replay), and REPLAY_REQUIRE_VENV=1 so a missing one fails.
export REPLAY_VENV=${REPLAY_VENV:-$(pwd)/.venv-replay}
if [ ! -x "$REPLAY_VENV/bin/python" ]; then
    python3 -m venv "$REPLAY_VENV"
fi
"$REPLAY_VENV/bin/pip" install --quiet --disable-pip-version-check "rosbags==0.11.9" numpy pillow
export REPLAY_REQUIRE_VENV=1
