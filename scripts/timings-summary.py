#!/usr/bin/env python3
"""Summarizes cargo's --timings report (cargo-timing.html) as docs/build.md tabulates it.

    python3 scripts/timings-summary.py $CARGO_TARGET_DIR/cargo-timings/cargo-timing.html [TOP]

Prints the build's wall time, the summed time of its units, the share of the wgpu backend's
crates, the top packages by summed unit time, and act-rs's own units (libraries, binaries,
test binaries, examples). A unit's time is its wall time while it ran beside others, so on two
cores the summed time is about twice the wall time.
"""
import collections
import json
import re
import sys

OURS = {"act-data", "act-model", "act-train", "act-infer", "act-eval", "act-rs"}
# The crates only the wgpu backend builds (Cargo.toml's dev-profile list).
GPU = set(
    "naga wgpu wgpu-core wgpu-hal wgpu-types ash glow gpu-allocator pliron rustc_apfloat cubecl "
    "cubecl-core cubecl-ir cubecl-opt cubecl-runtime cubecl-server cubecl-std cubecl-wgpu "
    "cubecl-monitoring cubek cubek-attention cubek-convolution cubek-interpolate cubek-matmul "
    "cubek-pool cubek-quant cubek-random cubek-reduce cubek-std cubek-tile burn-cubecl "
    "burn-cubecl-fusion burn-fusion burn-wgpu".split()
)


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    html = open(sys.argv[1], encoding="utf-8").read()
    m = re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S)
    if not m:
        sys.exit(f"{sys.argv[1]}: no UNIT_DATA (not a cargo --timings report?)")
    units = json.loads(m.group(1))
    top = int(sys.argv[2]) if len(sys.argv) > 2 else 25
    wall = max(u["start"] + u["duration"] for u in units)
    total = sum(u["duration"] for u in units)
    gpu = sum(u["duration"] for u in units if u["name"] in GPU)
    print(f"units {len(units)}, wall {wall / 60:.1f} min, summed {total / 60:.1f} min, "
          f"wgpu backend's crates {gpu / 60:.1f} min ({100 * gpu / total:.0f}%)")
    by_pkg = collections.Counter()
    for u in units:
        by_pkg[u["name"]] += u["duration"]
    print(f"top {top} packages by summed unit time:")
    for name, d in by_pkg.most_common(top):
        print(f"  {name:26s} {d:7.1f} s{'  (act-rs)' if name in OURS else ''}")
    kinds = collections.defaultdict(list)
    for u in units:
        if u["name"] not in OURS or u["mode"] == "run-custom-build":
            continue
        t = u["target"].strip()
        kind = ("example" if '"example"' in t else "test binary" if '"test"' in t
                else "unit tests" if "(test)" in t else "binary" if '"bin"' in t else "library")
        kinds[kind].append(u["duration"])
    print("act-rs's own units:")
    for kind, ds in sorted(kinds.items()):
        print(f"  {kind:12s} {len(ds):3d} units, {sum(ds):7.1f} s")


if __name__ == "__main__":
    main()
