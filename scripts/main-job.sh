#!/usr/bin/env bash
# The main job, end to end on a fresh machine: install the simulator, record 50 scripted
# transfer-cube demonstrations in MuJoCo, check them with act-data, train the CPU state-only ACT
# recipe (configs/aloha_sim_state.toml), evaluate it on 50 seeded episodes (action queue, then
# temporal ensembling 0.01), and print the success rates. Everything lands in out/main-job/:
#   transfer_cube/        the recorded LeRobot v3.0 dataset (+ .audit.json)
#   train/                metrics.jsonl, loss.png, doctor.json, checkpoints/
#   eval/, eval_ensemble/ eval.json, summary.png, videos/
#   report/               metrics.jsonl, loss.png, doctor.json, eval.json, summary.png, videos, report.json
# Restartable: a second run reuses the dataset, resumes or skips the training, redoes only what
# is missing. MAIN_JOB_STEPS overrides the training steps (for a quick look).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
out=out/main-job
mkdir -p "$out"
bash scripts/setup-system.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
# The simulator installs while cargo compiles (the build needs only setup-system's libhdf5).
bash evals/setup-sim.sh > "$out/setup-sim.log" 2>&1 &
sim_setup=$!
bash scripts/build.sh
wait "$sim_setup" || { cat "$out/setup-sim.log" >&2; exit 1; }
cat "$out/setup-sim.log"
bin="$CARGO_TARGET_DIR/debug"
ds=$out/transfer_cube
stamp() { echo "[main-job $(( $(date +%s) - start )) s] $*"; }

# 1. Demonstrations (kept when a previous run finished them).
if [ ! -f "$ds/meta/act_rs_sim.json" ]; then
    stamp "recording 50 scripted transfer-cube demonstrations"
    rm -rf "$ds"
    "$bin/act-eval" record --task transfer_cube --episodes 50 --seed 0 --out "$ds" --json | tail -1 > "$out/record.json"
fi
stamp "checking the dataset"
"$bin/act-data" info "$ds"
"$bin/act-data" audit "$ds" --expected-fps 50 --expected-frames 400
"$bin/act-data" validate "$ds"

# 2. Training: resume an unfinished run, skip a finished one.
steps=${MAIN_JOB_STEPS:-$(sed -n 's/^steps = \([0-9]*\)/\1/p' configs/aloha_sim_state.toml)}
train=$out/train
done_steps=0
if [ -f "$train/checkpoints/last/training_state/state.json" ]; then
    done_steps=$(sed -n 's/.*"step": *\([0-9]*\).*/\1/p' "$train/checkpoints/last/training_state/state.json")
fi
if [ "$done_steps" -ge "$steps" ]; then
    stamp "training already done ($done_steps steps)"
elif [ "$done_steps" -gt 0 ]; then
    stamp "resuming training at step $done_steps of $steps"
    "$bin/act-train" --resume "$train" --set "training.steps=$steps"
else
    stamp "training $steps steps"
    rm -rf "$train"
    "$bin/act-train" --config configs/aloha_sim_state.toml --set "dataset.path=$ds" \
        --set "output.dir=$train" --set "training.steps=$steps"
fi

# 3. Evaluation: 50 seeded episodes (seeds 1000-1049, as LeRobot and the original ACT).
# The state-only policy sees no image, so the render quality touches only the videos: `fast`
# (no multisampling, 1024 shadow maps) looks the same at 240x320 and renders in under half the
# time of `stock`, whose four videos were about half of the evaluations' time.
ckpt=$train/checkpoints/last
mkdir -p "$out/eval" "$out/eval_ensemble"
# Side by side: each rollout is mostly one simulator thread, so the two share the cores. The
# queue's progress shows here, the ensembling's goes to its log.
stamp "evaluating: action queue, and temporal ensembling 0.01 beside it (log: eval_ensemble/log.txt)"
"$bin/act-eval" rollout --checkpoint "$ckpt" --task transfer_cube --episodes 50 --seed 1000 \
    --ensemble 0.01 --videos 1 --quality fast --out "$out/eval_ensemble" --json \
    > "$out/eval_ensemble/stdout.txt" 2> "$out/eval_ensemble/log.txt" &
ensemble=$!
trap 'kill "$ensemble" 2>/dev/null || true' EXIT
"$bin/act-eval" rollout --checkpoint "$ckpt" --task transfer_cube --episodes 50 --seed 1000 \
    --videos 3 --quality fast --out "$out/eval" --json | tail -1 > "$out/eval/result.json"
if ! wait "$ensemble"; then
    echo "main-job: the temporal-ensembling evaluation failed; its log:" >&2
    tail -20 "$out/eval_ensemble/log.txt" >&2
    exit 1
fi
tail -1 "$out/eval_ensemble/stdout.txt" > "$out/eval_ensemble/result.json"

rate() { sed -n 's/.*"success_rate":\([0-9.]*\).*/\1/p' "$1"; }
q=$(rate "$out/eval/result.json")
e=$(rate "$out/eval_ensemble/result.json")
total=$(( $(date +%s) - start ))
cat > "$out/report.json" <<JSON
{"task": "transfer_cube", "recipe": "configs/aloha_sim_state.toml", "steps": $steps,
 "success_rate_queue": $q, "success_rate_ensemble_0.01": $e, "episodes": 50, "seconds": $total}
JSON
rep=$out/report
rm -rf "$rep" && mkdir -p "$rep"
cp "$train/metrics.jsonl" "$train/loss.png" "$out/report.json" "$rep/"
# The doctor's report, written by act-train at the end of the run (a resumed run that was
# already finished gets one now).
[ -f "$train/doctor.json" ] || "$bin/act-train" doctor "$train" --json > "$train/doctor.json" || true
cp "$train/doctor.json" "$rep/"
cp "$out/eval/eval.json" "$out/eval/summary.png" "$rep/"
cp "$out/eval_ensemble/eval.json" "$rep/eval_ensemble.json"
cp "$out/eval_ensemble/summary.png" "$rep/summary_ensemble.png"
cp -r "$out/eval/videos" "$rep/videos"
stamp "done"
echo "transfer cube, state-only ACT, 50 episodes: success $q (action queue), $e (temporal ensembling 0.01)"
echo "report: $rep/ (metrics.jsonl, loss.png, doctor.json, eval.json, summary.png, videos/)"
