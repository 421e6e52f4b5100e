#!/usr/bin/env bash
# The test suite: installs the system packages, the MuJoCo simulator (evals/setup-sim.sh) and the
# real openpi websocket client (infer/setup-client.sh), runs every workspace test on the CPU
# backend, then the wgpu backend's tests (Mesa's software Vulkan where there is no GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
bash evals/setup-sim.sh
bash infer/setup-client.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
cargo test --workspace
cargo test -p act-infer --features wgpu --test wgpu
