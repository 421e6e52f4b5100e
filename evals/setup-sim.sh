#!/usr/bin/env bash
# Installs the MuJoCo ALOHA simulator into evals/sim/.venv (git-ignored; ACT_SIM_VENV=DIR puts it
# elsewhere, e.g. ~/.local/share/act-rs/sim-venv, where act-eval also looks): gym-aloha 0.1.5 with
# mujoco 3.8.1 and dm-control 1.0.41, pinned (a plain `pip install mujoco` now gives 4.x), plus
# the Debian packages headless EGL rendering needs. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")"
VENV=${ACT_SIM_VENV:-sim/.venv}
PY=${ACT_SIM_PYTHON:-python3}

# Headless rendering (MUJOCO_GL=egl) through Mesa; a Python that can make virtualenvs.
need=()
"$PY" -m venv --help >/dev/null 2>&1 || need+=(python3-venv)
for p in libegl1 libegl-mesa0 libopengl0 libgl1-mesa-dri; do
    dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
    echo "setup-sim: installing ${need[*]}" >&2
    SUDO=$([ "$(id -u)" = 0 ] && echo "" || echo sudo)
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import gym_aloha, mujoco, dm_control" 2>/dev/null; then
    echo "setup-sim: creating $VENV" >&2
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip
    "$VENV/bin/pip" install -q "gym-aloha==0.1.5" "mujoco==3.8.1" "dm-control==1.0.41"
fi
"$VENV/bin/python" - <<'PY'
import mujoco, dm_control, gym_aloha, importlib.metadata as m
assert mujoco.__version__ == "3.8.1", mujoco.__version__
print("setup-sim: gym-aloha", m.version("gym-aloha"), "mujoco", mujoco.__version__, "dm-control", m.version("dm-control"))
PY
