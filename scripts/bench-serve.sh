#!/usr/bin/env bash
# act-infer serve measured on loopback: `act-infer serve-bench` (a closed loop at a fixed rate)
# against the server on LeRobot's default ACT shapes (random weights: --preset), beside the
# in-process chunk time of the same model (`act-infer bench`) and beside a Python websocket +
# msgpack echo server with no model (tests/interop/echo_server.py, the floor any Python server
# pays). One JSON line per run in out/bench-serve/, and a table.
#   bash scripts/bench-serve.sh            (BENCH_SECONDS=30 per run, BENCH_THREADS=2)
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${BENCH_SECONDS:-30}; threads=${BENCH_THREADS:-2}
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/act-rs/target}"
bash scripts/build.sh -q
bash infer/setup-client.sh >/dev/null
bin="$CARGO_TARGET_DIR/debug/act-infer"
py=infer/.client-venv/bin/python
out=out/bench-serve
mkdir -p "$out"
pid=""
stop() { if [ -n "$pid" ]; then kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi; pid=""; }
trap stop EXIT
# start NAME CMD...: runs a server that prints `listening on URL` first; sets $url.
start() {
    local name=$1; shift
    "$@" > "$out/$name.stdout" 2> "$out/$name.log" &
    pid=$!
    for _ in $(seq 600); do
        url=$(sed -n 's/^listening on //p' "$out/$name.stdout" | head -1)
        [ -n "$url" ] && return 0
        sleep 0.1
    done
    echo "$name did not start" >&2; cat "$out/$name.log" >&2; exit 1
}
# run NAME HZ [serve-bench args...]
run() {
    local name=$1 hz=$2; shift 2
    "$bin" serve-bench --url "$url" --hz "$hz" --seconds "$secs" --json "$@" > "$out/$name.json"
    echo "$name: $(cat "$out/$name.json")" >&2
}

for p in state-only aloha96x128 aloha; do
    iters=30; [ $p = aloha ] && iters=15
    "$bin" bench --preset $p --threads "$threads" --iters $iters --json 2>/dev/null > "$out/inprocess-$p.json"
done

start serve-state "$bin" serve --preset state-only --port 0 --threads "$threads"
run chunk-state-only 50
stop
start serve-aloha "$bin" serve --preset aloha --port 0 --threads "$threads"
run chunk-aloha-480x640 5
stop
start serve-step-state "$bin" serve --preset state-only --port 0 --threads "$threads" --mode step
run step-queue-state-only 50
stop
start serve-step-ens-state "$bin" serve --preset state-only --port 0 --threads "$threads" --mode step --ensemble 0.01
run step-ensemble-state-only 50
stop
start serve-step-96 "$bin" serve --preset aloha96x128 --port 0 --threads "$threads" --mode step
run step-queue-96x128 50
stop
start serve-step-ens-96 "$bin" serve --preset aloha96x128 --port 0 --threads "$threads" --mode step --ensemble 0.01
run step-ensemble-96x128 50
stop
start serve-step-pf-state "$bin" serve --preset state-only --port 0 --threads "$threads" --mode step --prefetch 1
run step-prefetch-state-only 50
stop
start serve-step-pf-96 "$bin" serve --preset aloha96x128 --port 0 --threads "$threads" --mode step --prefetch 2
run step-prefetch-96x128 50
stop
start echo-state "$py" tests/interop/echo_server.py --preset state-only --port 0
run python-echo-state-only 50
stop
start echo-aloha "$py" tests/interop/echo_server.py --preset aloha --port 0
run python-echo-480x640 5
stop

python3 - "$out" <<'PY'
import json, sys, pathlib
d = pathlib.Path(sys.argv[1])
j = lambda n: json.loads((d / f"{n}.json").read_text())
inproc = {p: j(f"inprocess-{p}") for p in ["state-only", "aloha96x128", "aloha"]}
print(f"in-process chunk median: " + ", ".join(f"{p} {r['chunk']['median_ms']:.2f} ms (p99 {r['chunk']['p99_ms']:.2f})" for p, r in inproc.items()))
print(f"{'run':28}{'Hz':>5}{'reqs':>6}{'lat p50':>9}{'p99':>8}{'max':>8}{'infer p50':>10}{'ovh p50':>9}{'ovh p99':>9}{'missed':>8}{'rate':>7}")
for n in ["chunk-state-only", "python-echo-state-only", "chunk-aloha-480x640", "python-echo-480x640",
          "step-queue-state-only", "step-ensemble-state-only", "step-queue-96x128", "step-ensemble-96x128",
          "step-prefetch-state-only", "step-prefetch-96x128"]:
    r = j(n)
    print(f"{n:28}{r['hz']:5.0f}{r['requests']:6d}{r['latency']['p50_ms']:9.3f}{r['latency']['p99_ms']:8.3f}"
          f"{r['latency']['max_ms']:8.2f}{r['infer']['p50_ms']:10.3f}{r['overhead']['p50_ms']:9.3f}"
          f"{r['overhead']['p99_ms']:9.3f}{r['missed_share'] * 100:7.2f}%{r['rate_hz']:7.1f}")
PY
