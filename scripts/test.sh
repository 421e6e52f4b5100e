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
# The wgpu backend (inference and training against the CPU), with burn's kernel fusion off and on.
cargo test -p act-infer -p act-train --features act-infer/wgpu-backend,act-train/wgpu-backend --test wgpu
cargo test -p act-infer -p act-train --features act-infer/wgpu,act-train/wgpu --test wgpu
