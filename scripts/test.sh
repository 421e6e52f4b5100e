#!/usr/bin/env bash
# The test suite: installs the system packages, the MuJoCo simulator (evals/setup-sim.sh) and the
# real openpi websocket client (infer/setup-client.sh), runs every workspace test: the CPU
# backend's, the simulator's, and the wgpu backend's with kernel fusion off and on (Mesa's
# software Vulkan where there is no GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
bash evals/setup-sim.sh
bash infer/setup-client.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
# Every workspace test, the CPU backend's and the simulator's, in one build that also holds the
# wgpu backend without kernel fusion, so its tests (inference and training against the CPU) run
# here too: enabling wgpu changes the features of shared crates (serde, hashbrown, ...), so a
# separate wgpu build would compile most of the dependency tree a second time.
cargo test --workspace --features act-infer/wgpu-backend,act-train/wgpu-backend
# The unit tests and the network's LeRobot parity tests again with the kernels capped at AVX2,
# so our AVX2 matrix kernel is held to the same tolerances on an AVX-512 machine too (the
# same build: ACT_RS_MAX_ISA is read at run time).
# The same packages and features as above, so nothing is rebuilt.
ACT_RS_MAX_ISA=avx2 cargo test --workspace --features act-infer/wgpu-backend,act-train/wgpu-backend \
  --lib --test lerobot_parity --test dropout_seed
# The wgpu tests again with burn's kernel fusion on (rebuilds burn and cubecl only).
cargo test -p act-infer -p act-train --features act-infer/wgpu,act-train/wgpu --test wgpu
