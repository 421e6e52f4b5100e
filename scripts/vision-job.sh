#!/usr/bin/env bash
# The camera job: record scripted demonstrations with one camera in MuJoCo, train the fast vision
# recipe (ResNet-18 from random init, joint state, no object pose) in segments, evaluate the
# checkpoint after each segment but the last, plot success against training wall-clock minutes,
# then evaluate the final checkpoint on 50 seeded episodes (action queue, then temporal
# ensembling 0.01), which are the curve's last points.
# Everything lands in out/vision-job/<task>/:
#   demos/                 the recorded LeRobot v3.0 dataset
#   train/                 metrics.jsonl, loss.png, checkpoints/
#   curve/step-N/          each segment's evaluation (eval.json, summary.png)
#   eval/, eval_ensemble/  the final evaluations
#   report/                report.json, curve.png, curve.jsonl, metrics.jsonl, loss.png,
#                          eval.json, summary.png, eval_ensemble.json, summary_ensemble.png, videos/
# Recording, training and evaluation times are reported apart; the curve's minutes are the
# training processes' own wall time. Restartable: a second run keeps the dataset, the finished
# segments and their evaluations.
#
# Settings (environment):
#   VISION_TASK=transfer_cube|insertion   the task (default transfer_cube) and with it the recipe:
#                                         configs/aloha_sim_vision_fast.toml or
#                                         configs/aloha_sim_insertion_vision_fast.toml
#   VISION_CONFIG, VISION_SIZE (HxW)      another recipe, the camera size it was made for (96x128)
#   VISION_EPISODES, VISION_JOBS (2)      demonstrations (50 for transfer_cube, 100 for
#                                         insertion), simulator processes recording them
#   VISION_STEPS, VISION_SEGMENTS (6)     training steps (the recipe's), segments evaluated along
#   VISION_CURVE_EPISODES (20)            episodes per segment evaluation (seeds 1000-...)
#   VISION_FINAL_EPISODES (50)            episodes of the final evaluations (seeds 1000-1049)
#   VISION_QUALITY (fast), VISION_CURVE_QUALITY (fast)  rendering of the recording and final
#                                         evaluations, and of the segment evaluations: `fast` is
#                                         gym-aloha's scene with 1024 shadow maps and no
#                                         multisampling (3x cheaper to render, mean pixel
#                                         difference 0.5 of 255); `stock` is gym-aloha's own
#   VISION_MAX_STEPS (400)                steps per evaluation episode
#   VISION_SET="KEY=VALUE ..."            extra training overrides
#   VISION_OUT (out/vision-job/<task>)    where it all goes
#   VISION_BIN=DIR                        use the act-data/act-train/act-eval binaries in DIR
#                                         instead of installing and building
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
task=${VISION_TASK:-transfer_cube}
case "$task" in
    transfer_cube) recipe=configs/aloha_sim_vision_fast.toml; default_episodes=50 ;;
    insertion) recipe=configs/aloha_sim_insertion_vision_fast.toml; default_episodes=100 ;;
    *) echo "vision-job: VISION_TASK must be transfer_cube or insertion, not '$task'" >&2; exit 2 ;;
esac
cfg=${VISION_CONFIG:-$recipe}
size=${VISION_SIZE:-96x128}
episodes=${VISION_EPISODES:-$default_episodes}
jobs=${VISION_JOBS:-2}
steps=${VISION_STEPS:-$(sed -n 's/^steps = \([0-9]*\)/\1/p' "$cfg")}
segments=${VISION_SEGMENTS:-6}
curve_episodes=${VISION_CURVE_EPISODES:-20}
final_episodes=${VISION_FINAL_EPISODES:-50}
quality=${VISION_QUALITY:-fast}
curve_quality=${VISION_CURVE_QUALITY:-fast}
max_steps=${VISION_MAX_STEPS:-400}
out=${VISION_OUT:-out/vision-job/$task}
read -r -a extra <<< "${VISION_SET:-}"
sets=()
for kv in "${extra[@]}"; do sets+=(--set "$kv"); done
if [ -z "$steps" ] || [ "$segments" -lt 1 ]; then
    echo "vision-job: no training.steps in $cfg (set VISION_STEPS), or VISION_SEGMENTS < 1" >&2
    exit 2
fi

if [ -n "${VISION_BIN:-}" ]; then
    bin=$VISION_BIN
else
    bash scripts/setup-system.sh
    bash evals/setup-sim.sh
    export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
    bash scripts/build.sh
    bin="$CARGO_TARGET_DIR/debug"
fi
ds=$out/demos
train=$out/train
mkdir -p "$out"
stamp() { echo "[vision-job $(( $(date +%s) - start )) s] $*"; }
now() { date +%s.%N; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
rate() { sed -n 's/.*"success_rate":\([0-9.]*\).*/\1/p' "$1"; }
# A rollout's 95% interval and chunk boundary ratio from its --json line, as JSON values.
field() { python3 -c 'import json,sys; print(json.dumps(json.loads(open(sys.argv[1]).read())[sys.argv[2]]))' "$1" "$2"; }

# 1. Demonstrations, rendered by the simulator at the policy's camera size.
if [ ! -f "$ds/meta/act_rs_sim.json" ]; then
    stamp "recording $episodes scripted $task demonstrations, camera top at $size, $jobs processes"
    rm -rf "$ds"
    t0=$(now)
    "$bin/act-eval" record --task "$task" --episodes "$episodes" --seed 0 --cameras top \
        --size "$size" --quality "$quality" --jobs "$jobs" --out "$ds" --json | tail -1 > "$out/record.json"
    secs "$t0" "$(now)" > "$out/record_seconds"
fi
record_s=$(cat "$out/record_seconds" 2>/dev/null || echo 0)
stamp "checking the dataset (recorded in $record_s s)"
"$bin/act-data" info "$ds"
"$bin/act-data" audit "$ds" --expected-fps 50 --expected-frames 400
"$bin/act-data" validate "$ds"

# 2. Training in segments (--until: the schedule spans all the steps, so the segments are the
#    uninterrupted run), each but the last followed by an evaluation on the curve.
seg=$(( (steps + segments - 1) / segments ))
curve=$out/curve.jsonl
touch "$curve"
train_s=$(cat "$out/train_seconds" 2>/dev/null || echo 0)
eval_s=$(cat "$out/curve_eval_seconds" 2>/dev/null || echo 0)
for k in $(seq 1 "$segments"); do
    until=$(( k * seg < steps ? k * seg : steps ))
    done_steps=0
    if [ -f "$train/checkpoints/last/training_state/state.json" ]; then
        done_steps=$(sed -n 's/.*"step": *\([0-9]*\).*/\1/p' "$train/checkpoints/last/training_state/state.json")
    fi
    if [ "$done_steps" -lt "$until" ]; then
        stamp "training to step $until of $steps"
        t0=$(now)
        if [ "$done_steps" -gt 0 ]; then
            "$bin/act-train" --resume "$train" --until "$until"
        else
            rm -rf "$train"
            "$bin/act-train" --config "$cfg" --set "dataset.path=$ds" --set "output.dir=$train" \
                --set "training.steps=$steps" "${sets[@]}" --until "$until"
        fi
        train_s=$(awk -v a="$train_s" -v b="$(secs "$t0" "$(now)")" 'BEGIN { printf "%.1f", a + b }')
        echo "$train_s" > "$out/train_seconds"
    fi
    # The last segment's point is the final evaluations' (step 3).
    if [ "$until" -lt "$steps" ] && ! grep -q "\"step\":$until," "$curve"; then
        stamp "evaluating step $until on $curve_episodes episodes"
        t0=$(now)
        pt=$out/curve/step-$until
        mkdir -p "$pt"
        "$bin/act-eval" rollout --checkpoint "$train/checkpoints/last" --task "$task" \
            --episodes "$curve_episodes" --seed 1000 --quality "$curve_quality" \
            --max-steps "$max_steps" --out "$pt" --json | tail -1 > "$pt/result.json"
        eval_s=$(awk -v a="$eval_s" -v b="$(secs "$t0" "$(now)")" 'BEGIN { printf "%.1f", a + b }')
        echo "$eval_s" > "$out/curve_eval_seconds"
        printf '{"step":%d,"train_minutes":%s,"success_rate":%s,"episodes":%d,"seed":1000,"label":"%d episodes, action queue","chunk_boundary_ratio":%s}\n' \
            "$until" "$(awk -v s="$train_s" 'BEGIN { printf "%.2f", s / 60 }')" "$(rate "$pt/result.json")" \
            "$curve_episodes" "$curve_episodes" "$(field "$pt/result.json" chunk_boundary_ratio)" >> "$curve"
        "$bin/act-eval" curve --points "$curve" --task "$task" --out "$out/curve.png" \
            --title "$task, one ${size} camera, ResNet-18 from random init"
    fi
done

# 3. The final checkpoint on the published protocol's seeds, both ways of executing chunks.
ckpt=$train/checkpoints/last
train_min=$(awk -v s="$train_s" 'BEGIN { printf "%.2f", s / 60 }')
mkdir -p "$out/eval" "$out/eval_ensemble"
t0=$(now)
# Side by side: each rollout is mostly one simulator thread, so the two share the cores.
stamp "evaluating the final checkpoint on $final_episodes episodes, action queue and temporal ensembling 0.01 side by side (logs: eval/log.txt, eval_ensemble/log.txt)"
"$bin/act-eval" rollout --checkpoint "$ckpt" --task "$task" --episodes "$final_episodes" --seed 1000 \
    --quality "$quality" --max-steps "$max_steps" --videos 3 --out "$out/eval" --json \
    > "$out/eval/stdout.txt" 2> "$out/eval/log.txt" &
queue=$!
"$bin/act-eval" rollout --checkpoint "$ckpt" --task "$task" --episodes "$final_episodes" --seed 1000 \
    --quality "$quality" --max-steps "$max_steps" --ensemble 0.01 --videos 1 --out "$out/eval_ensemble" \
    --json > "$out/eval_ensemble/stdout.txt" 2> "$out/eval_ensemble/log.txt" &
ensemble=$!
for p in "$queue:$out/eval" "$ensemble:$out/eval_ensemble"; do
    if ! wait "${p%%:*}"; then
        echo "vision-job: the evaluation in ${p#*:} failed; its log:" >&2
        tail -20 "${p#*:}/log.txt" >&2
        exit 1
    fi
    tail -1 "${p#*:}/stdout.txt" > "${p#*:}/result.json"
done
final_s=$(secs "$t0" "$(now)")
q=$(rate "$out/eval/result.json")
e=$(rate "$out/eval_ensemble/result.json")
last=$(( final_episodes - 1 + 1000 ))
final_curve=$out/curve_final.jsonl
cp "$curve" "$final_curve"
printf '{"step":%d,"train_minutes":%s,"success_rate":%s,"episodes":%d,"seed":1000,"label":"final, %d episodes, action queue","chunk_boundary_ratio":%s}\n' \
    "$steps" "$train_min" "$q" "$final_episodes" "$final_episodes" "$(field "$out/eval/result.json" chunk_boundary_ratio)" >> "$final_curve"
printf '{"step":%d,"train_minutes":%s,"success_rate":%s,"episodes":%d,"seed":1000,"label":"final, %d episodes, temporal ensembling 0.01"}\n' \
    "$steps" "$train_min" "$e" "$final_episodes" "$final_episodes" >> "$final_curve"
"$bin/act-eval" curve --points "$final_curve" --task "$task" --out "$out/curve.png" \
    --title "$task, one ${size} camera, ResNet-18 from random init"

total=$(( $(date +%s) - start ))
cat > "$out/report.json" <<JSON
{"task": "$task", "recipe": "$cfg", "camera": "top", "size": "$size", "demonstrations": $episodes,
 "rendering": "$quality", "steps": $steps, "segments": $segments,
 "success_rate_queue": $q, "success_rate_ensemble_0.01": $e,
 "success_ci95_queue": $(field "$out/eval/result.json" success_ci95),
 "success_ci95_ensemble_0.01": $(field "$out/eval_ensemble/result.json" success_ci95),
 "chunk_boundary_ratio_queue": $(field "$out/eval/result.json" chunk_boundary_ratio),
 "episodes": $final_episodes, "seeds": "1000-$last", "curve_episodes": $curve_episodes,
 "record_seconds": $record_s, "train_minutes": $train_min, "curve_eval_seconds": $eval_s,
 "final_eval_seconds": $final_s, "seconds": $total}
JSON
rep=$out/report
rm -rf "$rep" && mkdir -p "$rep"
cp "$train/metrics.jsonl" "$train/loss.png" "$out/report.json" "$out/curve.png" "$rep/"
cp "$final_curve" "$rep/curve.jsonl"
cp "$out/eval/eval.json" "$out/eval/summary.png" "$rep/"
cp "$out/eval_ensemble/eval.json" "$rep/eval_ensemble.json"
cp "$out/eval_ensemble/summary.png" "$rep/summary_ensemble.png"
cp -r "$out/eval/videos" "$rep/videos"
stamp "done"
echo "$task, one $size camera, $steps steps in $train_min training minutes (recording $record_s s):" \
    "success $q (action queue), $e (temporal ensembling 0.01) over seeds 1000-$last"
echo "report: $rep/ (report.json, curve.png, metrics.jsonl, loss.png, eval.json, summary.png, videos/)"
