#!/usr/bin/env bash
# The build every script runs: act-rs's four binaries (act-data, act-train, act-infer, act-eval)
# in the dev profile, which is optimized (see Cargo.toml). The same packages and features each
# time, so once one script has built them another compiles nothing again. Arguments go to cargo
# (e.g. -q). The binaries land in $CARGO_TARGET_DIR/debug/.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
# ACT_RS_TIMINGS=1 writes cargo's build timings ($CARGO_TARGET_DIR/cargo-timings/, see docs/build.md).
cargo build --workspace --bins ${ACT_RS_TIMINGS:+--timings} "$@"
