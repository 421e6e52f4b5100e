#!/usr/bin/env bash
# act-train bench beside PyTorch LeRobot's training step on the same machine, in the same run, same
# preset, batch and threads; prints both and the ratio (act-rs / PyTorch; below 1: act-rs faster).
# ROUNDS alternates the two that many times; ISA=avx2 (or avx512, sse, generic) caps both sides'
# vector code, so an AVX-512 machine measures what an AVX2-only one runs (scripts/isa-env.sh).
#   LEROBOT_PY=~/.cache/act-rs/lerobot-venv/bin/python bash scripts/bench-train-vs-pytorch.sh aloha96x128 2 10
#   ISA=avx2 ROUNDS=3 bash scripts/bench-train-vs-pytorch.sh state-only 2 10
# BASE=path/to/an/older/act-train adds that build to each round (the change's own ratio).
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:-aloha96x128}; threads=${2:-2}; steps=${3:-10}; batch=${4:-8}
py=${LEROBOT_PY:-$HOME/.cache/act-rs/lerobot-venv/bin/python}
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
source scripts/isa-env.sh
bash scripts/build.sh -q
for round in $(seq "${ROUNDS:-1}"); do
rs=$("$CARGO_TARGET_DIR/debug/act-train" bench --preset "$preset" --threads "$threads" --steps "$steps" --batch-size "$batch" --json 2>/dev/null)
base='{}'
if [ -n "${BASE:-}" ]; then
  base=$("$BASE" bench --preset "$preset" --threads "$threads" --steps "$steps" --batch-size "$batch" --json 2>/dev/null)
fi
pt=$(env ${pt_env[@]+"${pt_env[@]}"} HF_HUB_OFFLINE=1 "$py" tests/interop/bench_lerobot_train.py --preset "$preset" --threads "$threads" --steps "$steps" --batch-size "$batch" 2>/dev/null | tail -1)
python3 - "$rs" "$pt" "$round" "$base" <<'PY'
import json, sys
rs, pt, base = json.loads(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[4])
print(f"round {sys.argv[3]}: training step, {rs['config']}, batch {rs['batch_size']}, {rs['threads']} threads, {rs['steps']} steps, act-rs at {rs['isa']}, PyTorch {pt['torch']} at {pt['isa']} (oneDNN {pt['onednn_max_isa']}, MKL {pt['mkl_instructions']})")
print(f"{'':22}{'act-rs':>12}{'PyTorch':>12}{'ratio':>8}")
for k in ["step_median_ms", "step_min_ms", "step_p90_ms", "first_step_ms", "peak_rss_mb"]:
    a, b = rs[k], pt[k]
    print(f"{k:22}{a:12.1f}{b:12.1f}{a / b:8.2f}")
if base:
    b = base["step_median_ms"]
    print(f"{'base build median':22}{b:12.1f}{'':12}{b / pt['step_median_ms']:8.2f}   this build / base {rs['step_median_ms'] / b:.2f}")
print(json.dumps({"bench": "train_step", "preset": rs["config"], "act_rs_ms": rs["step_median_ms"], "pytorch_ms": pt["step_median_ms"], "ratio": rs["step_median_ms"] / pt["step_median_ms"], "act_rs_isa": rs["isa"], "pytorch_isa": pt["isa"]}))
PY
done
