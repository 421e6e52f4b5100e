#!/usr/bin/env python3
"""PyTorch LeRobot's side of `act-infer bench`: the same presets with random weights, the same
measurements, one JSON line (fp32, eager, CPU).

    /tmp/lerobot-venv/bin/python tests/interop/bench_lerobot_policy.py --preset state-only --threads 2 --iters 30
"""

import argparse
import json
import os
import resource
import statistics
import time

import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def latency(ms: list[float]) -> dict:
    ms = sorted(ms)
    q = lambda p: ms[round((len(ms) - 1) * p)]
    return {"median_ms": q(0.5), "p90_ms": q(0.9), "p99_ms": q(0.99), "max_ms": q(1.0), "hz": 1000.0 / q(1.0)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="aloha", choices=["aloha", "aloha96x128", "state-only"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=20)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,))}
    hw = {"aloha": (480, 640), "aloha96x128": (96, 128)}.get(a.preset)
    if hw:
        inputs["observation.images.top"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *hw))
    else:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(7,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    cfg = ACTConfig(input_features=inputs, output_features=outputs, pretrained_backbone_weights=None, device="cpu")
    policy = ACTPolicy(cfg).eval()
    batch = {"observation.state": torch.rand(1, 14)}
    if hw:
        batch["observation.images.top"] = torch.rand(1, 3, *hw)
    else:
        batch["observation.environment_state"] = torch.rand(1, 7)

    def timed(f) -> float:
        t = time.perf_counter()
        f()
        return (time.perf_counter() - t) * 1e3

    with torch.inference_mode():
        first = timed(lambda: policy.predict_action_chunk(batch))
        chunk = [timed(lambda: policy.predict_action_chunk(batch)) for _ in range(a.iters)]
        policy.config.temporal_ensemble_coeff = 0.01
        from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
        policy.temporal_ensembler = ACTTemporalEnsembler(0.01, cfg.chunk_size)
        policy.reset()
        ens = [timed(lambda: policy.select_action(batch)) for _ in range(a.iters)]
        policy.config.temporal_ensemble_coeff = None
        policy.reset()
        queue = [timed(lambda: policy.select_action(batch)) for _ in range(a.iters * cfg.n_action_steps)]
    print(json.dumps({
        "chunk": latency(chunk), "select_ensemble": latency(ens), "select_queue": latency(queue),
        "first_call_ms": first, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "device": "cpu (PyTorch eager fp32)", "threads": a.threads, "iters": a.iters,
        "config": a.preset, "torch": torch.__version__,
        # The ATen kernels in use (ATEN_CPU_CAPABILITY caps them; ONEDNN_MAX_CPU_ISA caps oneDNN's,
        # MKL_ENABLE_INSTRUCTIONS MKL's SGEMM, which runs the linear layers).
        "isa": torch.backends.cpu.get_cpu_capability(),
        "onednn_max_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", "native"),
        "mkl_instructions": os.environ.get("MKL_ENABLE_INSTRUCTIONS", "native"),
    }))


if __name__ == "__main__":
    main()
