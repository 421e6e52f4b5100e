#!/usr/bin/env bash
# Installs the real openpi websocket client into infer/.client-venv (git-ignored) for act-infer
# serve's interop tests: openpi-client 0.1.2 (with its websockets and msgpack), safetensors to
# read the fixtures, and typing_extensions, which openpi-client 0.1.2 imports without declaring it.
# Pinned, as evals/setup-sim.sh pins the simulator. Idempotent.
set -euo pipefail
cd "$(dirname "$0")"
VENV=.client-venv
PY=${ACT_CLIENT_PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import openpi_client.websocket_client_policy, safetensors" 2>/dev/null; then
    echo "setup-client: creating infer/$VENV" >&2
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install -q "openpi-client==0.1.2" "safetensors==0.8.0" "websockets==17.4" "msgpack==1.2.4" "typing_extensions==4.16.0"
fi
"$VENV/bin/python" -c "import importlib.metadata as m; print('setup-client: openpi-client', m.version('openpi-client'), 'websockets', m.version('websockets'))"
