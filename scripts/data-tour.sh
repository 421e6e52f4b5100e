#!/usr/bin/env bash
# A tour of act-data on the bundled fixtures: inspect, check and sample the LeRobot datasets,
# import the bundled ALOHA HDF5 episodes and audit them, list and convert the bundled ROS bags,
# leaving the results in out/data-tour/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
bash scripts/build.sh
bin="$CARGO_TARGET_DIR/debug/act-data"
out=out/data-tour
mkdir -p "$out"
ds=tests/fixtures/v30_mixed
set -x
"$bin" info "$ds"
"$bin" info "$ds" --json > "$out/info.json"
"$bin" stats "$ds" --json > "$out/stats.json"
"$bin" validate tests/fixtures/v30_state
"$bin" sample "$ds" --index 15 --chunk-size 10 --out "$out/sample-15.safetensors"
"$bin" plot "$ds" --episode 2 --chunks 3 --chunk-size 8 --out "$out/chunks.png"
rm -rf "$out/aloha" "$out/aloha.audit.json"
"$bin" convert --from aloha-hdf5 tests/fixtures/aloha_hdf5 "$out/aloha" --task "transfer the cube"
"$bin" audit "$out/aloha"
"$bin" topics tests/fixtures/rosbag/ros1/ep_001.bag
rm -rf "$out/rosbag" "$out/rosbag.convert.json"
"$bin" convert --from rosbag tests/fixtures/rosbag/ros2_mcap "$out/rosbag" --fps 50 --task "wave" \
  --map /joint_states=observation.state --map /joint_states.velocity=observation.velocity \
  --map /cmd=action --map /wrist/jpeg=observation.images.wrist
"$bin" info "$out/rosbag"
set +x
echo "data tour done: results in $out/"
