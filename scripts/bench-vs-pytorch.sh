#!/usr/bin/env bash
# act-infer bench beside PyTorch LeRobot on the same machine, in the same run, same preset and
# threads; prints both and the ratios (act-rs / PyTorch; below 1 means act-rs is faster).
# ROUNDS alternates the two that many times; ISA=avx2 (or avx512, sse, generic) caps both sides'
# vector code, so an AVX-512 machine measures what an AVX2-only one runs (scripts/isa-env.sh).
#   bash scripts/bench-vs-pytorch.sh state-only 2 30   (LEROBOT_PY: the LeRobot venv's python)
#   ISA=avx2 ROUNDS=3 bash scripts/bench-vs-pytorch.sh aloha 2 20
# BASE=path/to/an/older/act-infer adds that build to each round (the change's own ratio).
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:-state-only}; threads=${2:-2}; iters=${3:-20}
py=${LEROBOT_PY:-$HOME/.cache/act-rs/lerobot-venv/bin/python}
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
source scripts/isa-env.sh
bash scripts/build.sh -q
for round in $(seq "${ROUNDS:-1}"); do
rs=$("$CARGO_TARGET_DIR/debug/act-infer" bench --preset "$preset" --threads "$threads" --iters "$iters" --json 2>/dev/null)
base='{}'
if [ -n "${BASE:-}" ]; then
  base=$("$BASE" bench --preset "$preset" --threads "$threads" --iters "$iters" --json 2>/dev/null)
fi
pt=$(env ${pt_env[@]+"${pt_env[@]}"} HF_HUB_OFFLINE=1 "$py" tests/interop/bench_lerobot_policy.py --preset "$preset" --threads "$threads" --iters "$iters" 2>/dev/null | tail -1)
python3 - "$rs" "$pt" "$round" "$base" <<'PY'
import json, sys
rs, pt, base = json.loads(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[4])
print(f"round {sys.argv[3]}: preset {rs['config']}, {rs['threads']} threads, act-rs at {rs['isa']}, PyTorch {pt['torch']} at {pt['isa']} (oneDNN {pt['onednn_max_isa']}, MKL {pt['mkl_instructions']})")
print(f"{'':22}{'act-rs':>12}{'PyTorch':>12}{'ratio':>8}")
for k in ["chunk", "select_ensemble", "select_queue"]:
    a, b = rs[k]["median_ms"], pt[k]["median_ms"]
    print(f"{k + ' median ms':22}{a:12.2f}{b:12.2f}{(a / b if b else float('nan')):8.2f}")
a, b = rs["chunk"]["p99_ms"], pt["chunk"]["p99_ms"]
print(f"{'chunk p99 ms':22}{a:12.2f}{b:12.2f}{a / b:8.2f}")
print(f"{'first call ms':22}{rs['first_call_ms']:12.1f}{pt['first_call_ms']:12.1f}{rs['first_call_ms'] / pt['first_call_ms']:8.2f}")
print(f"{'peak RSS MB':22}{rs['peak_rss_mb']:12.0f}{pt['peak_rss_mb']:12.0f}{rs['peak_rss_mb'] / pt['peak_rss_mb']:8.2f}")
if base:
    b = base["chunk"]["median_ms"]
    print(f"{'base chunk median ms':22}{b:12.2f}{'':12}{b / pt['chunk']['median_ms']:8.2f}   this build / base {rs['chunk']['median_ms'] / b:.2f}")
print(json.dumps({"bench": "chunk", "preset": rs["config"], "act_rs_ms": rs["chunk"]["median_ms"], "pytorch_ms": pt["chunk"]["median_ms"], "ratio": rs["chunk"]["median_ms"] / pt["chunk"]["median_ms"], "act_rs_isa": rs["isa"], "pytorch_isa": pt["isa"]}))
PY
done
