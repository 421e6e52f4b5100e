#!/usr/bin/env bash
# The test suite: installs the system packages, the MuJoCo simulator (evals/setup-sim.sh) and the
# real openpi websocket client (infer/setup-client.sh), runs every workspace test: the CPU
# backend's, the simulator's, and the wgpu backend's with kernel fusion on and off (Mesa's
# software Vulkan where there is no GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
# The simulator and the client install while cargo compiles (the build needs only
# setup-system's libhdf5).
setup_log=$(mktemp)
(bash evals/setup-sim.sh && bash infer/setup-client.sh) > "$setup_log" 2>&1 &
setups=$!
# One build for every run below (the same packages and features each time, so nothing is
# rebuilt): the workspace with the wgpu backend and burn's kernel fusion. `--tests` builds the
# libraries' unit tests, one integration-test binary per crate and the binaries those run.
# ACT_RS_TIMINGS=1 writes cargo's build timings ($CARGO_TARGET_DIR/cargo-timings/, see docs/build.md).
FEATURES=act-infer/wgpu,act-train/wgpu
cargo test --workspace --features "$FEATURES" --tests --no-run ${ACT_RS_TIMINGS:+--timings}
wait "$setups" || { cat "$setup_log" >&2; exit 1; }
cat "$setup_log"
cargo test --workspace --features "$FEATURES" --tests
# The unit tests and the network's LeRobot parity tests again with the kernels capped at AVX2,
# so our AVX2 matrix kernel is held to the same tolerances on an AVX-512 machine too
# (ACT_RS_MAX_ISA is read at run time).
ACT_RS_MAX_ISA=avx2 cargo test --workspace --features "$FEATURES" --lib
ACT_RS_MAX_ISA=avx2 cargo test --workspace --features "$FEATURES" --test integration -- \
  lerobot_parity:: dropout_seed::
# The wgpu tests again with kernel fusion off: burn's setting runs every op as its own kernel,
# as a build without fusion does (act-train's runs inherit it).
BURN_FUSION_MAX_EXPLORATIONS=0 cargo test --workspace --features "$FEATURES" --test integration -- wgpu::
