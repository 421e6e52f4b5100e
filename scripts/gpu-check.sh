#!/usr/bin/env bash
# One prepared check of act-rs on a machine with a GPU, from prebuilt binaries (no Rust, no
# network): the adapters wgpu finds, the inference bench at the three presets, the training bench
# at 480x640 with batch 8 and 32, and a short training on a bundled dataset whose loss must fall.
# Writes OUT/gpu-check.json (everything) and prints a short table. Every step has a time limit
# (30 + 3 x 50 + 2 x 75 + 130 s): at most about 8 minutes even where each one runs out.
#
# Build the binaries where Rust is (README, "Train on a GPU"), copy them with this repository's
# configs/, tests/fixtures/v30_mixed and scripts/, then on the GPU machine:
#     bash scripts/gpu-check.sh --bin DIR_WITH_BINARIES --out gpu-report
# --quick: fewer iterations (for a check of the script itself on a software Vulkan).
set -uo pipefail
cd "$(dirname "$0")/.."

BIN=target/release
OUT=gpu-report
QUICK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) BIN="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --quick) QUICK=1; shift ;;
    *) echo "usage: gpu-check.sh [--bin DIR] [--out DIR] [--quick]" >&2; exit 2 ;;
  esac
done
INFER="$BIN/act-infer"
TRAIN="$BIN/act-train"
for b in "$INFER" "$TRAIN"; do
  [ -x "$b" ] || { echo "gpu-check: no executable $b (build with --features wgpu, see README)" >&2; exit 2; }
done
mkdir -p "$OUT"
LOG="$OUT/gpu-check.log"
: > "$LOG"
if [ "$QUICK" = 1 ]; then ITERS=3; TSTEPS=2; TRAIN_STEPS=30; else ITERS=50; TSTEPS=10; TRAIN_STEPS=300; fi

# A step that may fail: its JSON, or {"error": ...} with the last lines of its stderr.
run_json() {
  local name="$1" limit="$2"; shift 2
  local out err rc
  err=$(mktemp)
  out=$(timeout "$limit" "$@" 2> "$err" | tail -n 1)
  rc=${PIPESTATUS[0]}
  cat "$err" >> "$LOG"
  if [ "$rc" -ne 0 ] || [ -z "$out" ]; then
    local why
    why=$(tail -n 3 "$err" | tr '\n"\\' '   ')
    [ "$rc" -eq 124 ] && why="timed out after $limit s. $why"
    out="{\"error\": \"exit $rc: $why\"}"
  fi
  rm -f "$err"
  echo "$out"
}

echo "== adapters" | tee -a "$LOG"
ADAPTERS=$(timeout 30 "$INFER" devices 2>> "$LOG")
if [ -z "$ADAPTERS" ]; then
  WHY=$(tail -n 1 "$LOG" | tr '"\\' "  ")
  ADAPTERS_JSON="{\"error\": \"$WHY\"}"
  echo "no adapter: $WHY"
else
  ADAPTERS_JSON="[$(echo "$ADAPTERS" | paste -sd, -)]"
  echo "$ADAPTERS"
fi
DRIVER=""
command -v nvidia-smi > /dev/null && DRIVER=$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null | head -n 1)
command -v vulkaninfo > /dev/null && vulkaninfo --summary >> "$LOG" 2>&1

echo "== inference bench (wgpu)"
declare -A INF
for p in state-only aloha96x128 aloha; do
  INF[$p]=$(run_json "infer-$p" 50 "$INFER" bench --device wgpu --preset "$p" --iters "$ITERS" --json)
  echo "$p: ${INF[$p]}" | cut -c1-200
done

echo "== training bench (wgpu, 480x640)"
declare -A TRB
for b in 8 32; do
  TRB[$b]=$(run_json "train-$b" 75 "$TRAIN" bench --device wgpu --preset aloha --batch-size "$b" --steps "$TSTEPS" --json)
  echo "batch $b: ${TRB[$b]}" | cut -c1-200
done

echo "== training ($TRAIN_STEPS steps, 96x128 recipe, bundled dataset)"
RUN="$OUT/train-run"
rm -rf "$RUN" "$OUT/frame-cache"
START=$(date +%s)
timeout 130 "$TRAIN" --config configs/aloha_sim_vision_96x128.toml --quiet --json \
  --set "dataset.path=\"tests/fixtures/v30_mixed\"" \
  --set 'dataset.cameras=["observation.images.wrist"]' \
  --set "dataset.cache_dir=\"$OUT/frame-cache\"" \
  --set "dataset.val_fraction=0.0" \
  --set 'dataset.image_size=[96, 128]' \
  --set "training.warmup_steps=20" \
  --set "output.dir=\"$RUN\"" \
  --set 'device.kind="wgpu"' \
  --set "training.steps=$TRAIN_STEPS" --set "training.batch_size=8" \
  --set "training.log_freq=10" --set "training.save_freq=$TRAIN_STEPS" --set "training.val_freq=0" \
  --set "training.num_workers=1" >> "$LOG" 2>&1
TRAIN_RC=$?
TRAIN_S=$(( $(date +%s) - START ))
FIRST=""; LAST=""
if [ -f "$RUN/metrics.jsonl" ]; then
  FIRST=$(grep '"split":"train"' "$RUN/metrics.jsonl" | head -n 1 | sed 's/.*"loss":\([0-9.eE+-]*\).*/\1/')
  LAST=$(grep '"split":"train"' "$RUN/metrics.jsonl" | tail -n 1 | sed 's/.*"loss":\([0-9.eE+-]*\).*/\1/')
fi
# The loss must halve (with --quick's few steps, only fall).
FACTOR=0.5; [ "$QUICK" = 1 ] && FACTOR=1.0
FALLS=false
if [ -n "$FIRST" ] && [ -n "$LAST" ] && awk "BEGIN {exit !($LAST < $FACTOR * $FIRST)}"; then FALLS=true; fi
echo "exit $TRAIN_RC in $TRAIN_S s: loss $FIRST -> $LAST (falls: $FALLS)"

cat > "$OUT/gpu-check.json" <<EOF
{
  "date": "$(date -u +%Y-%m-%dT%H:%M:%SZ)",
  "host": "$(hostname)",
  "cpu": "$(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2 | sed 's/^ //')",
  "nvidia_smi": "$DRIVER",
  "adapters": $ADAPTERS_JSON,
  "inference": {"state-only": ${INF[state-only]}, "aloha96x128": ${INF[aloha96x128]}, "aloha": ${INF[aloha]}},
  "training_bench_480x640": {"batch_8": ${TRB[8]}, "batch_32": ${TRB[32]}},
  "training": {"steps": $TRAIN_STEPS, "exit": $TRAIN_RC, "seconds": $TRAIN_S, "first_loss": ${FIRST:-null}, "last_loss": ${LAST:-null}, "loss_falls": $FALLS}
}
EOF

# The table, from the JSON lines (no jq needed).
field() { echo "$1" | sed -n "s/.*\"$2\":{\"median_ms\":\([0-9.]*\).*/\1/p" | head -n 1; }
num() { echo "$1" | sed -n "s/.*\"$2\":\([0-9.]*\).*/\1/p" | head -n 1; }
echo
echo "| check | result |"
echo "| --- | --- |"
echo "| adapter | $(echo "$ADAPTERS" | grep '"default":true' | sed -n 's/.*"name":"\([^"]*\)".*"backend":"\([^"]*\)".*/\1 (\2)/p' | head -n 1) |"
for p in state-only aloha96x128 aloha; do
  echo "| inference chunk, $p | $(field "${INF[$p]}" chunk) ms (median) |"
done
for b in 8 32; do
  echo "| training step, 480x640, batch $b | $(num "${TRB[$b]}" step_median_ms) ms, $(num "${TRB[$b]}" samples_per_s) samples/s |"
done
echo "| training $TRAIN_STEPS steps | exit $TRAIN_RC, $TRAIN_S s, loss $FIRST -> $LAST, falls: $FALLS |"
echo
echo "wrote $OUT/gpu-check.json (log: $LOG)"
[ "$FALLS" = true ]
