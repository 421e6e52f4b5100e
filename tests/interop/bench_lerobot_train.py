#!/usr/bin/env python3
"""PyTorch LeRobot's side of `act-train bench`: the same presets, random inputs, the training step
LeRobot's lerobot_train.update_policy takes (policy.forward -> loss.backward ->
clip_grad_norm_(10) -> AdamW step -> zero_grad, with the ACT preset's optimizer and parameter
groups), fp32 on the CPU; one JSON line.

    ~/.cache/act-rs/lerobot-venv/bin/python tests/interop/bench_lerobot_train.py --preset aloha96x128 --threads 2 --steps 10
"""

import argparse
import json
import os
import resource
import time

import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="aloha96x128", choices=["aloha", "aloha96x128", "state-only"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,))}
    hw = {"aloha": (480, 640), "aloha96x128": (96, 128)}.get(a.preset)
    if hw:
        inputs["observation.images.top"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, *hw))
    else:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(7,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    cfg = ACTConfig(input_features=inputs, output_features=outputs, pretrained_backbone_weights=None, device="cpu")
    policy = ACTPolicy(cfg)
    policy.train()
    opt_cfg = cfg.get_optimizer_preset()
    optimizer = opt_cfg.build(policy.get_optim_params())
    b, n = a.batch_size, cfg.chunk_size

    def batch():
        x = {"observation.state": torch.randn(b, 14), "action": torch.randn(b, n, 14)}
        x["action_is_pad"] = (torch.arange(n) >= n * 4 // 5).expand(b, n).clone()
        if hw:
            x["observation.images.top"] = torch.randn(b, 3, *hw)
        else:
            x["observation.environment_state"] = torch.randn(b, 7)
        return x

    def step() -> float:
        x = batch()
        t = time.perf_counter()
        loss, _ = policy.forward(x)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        return (time.perf_counter() - t) * 1e3

    first = step()
    times = sorted(step() for _ in range(a.steps))
    q = lambda p: times[round((len(times) - 1) * p)]
    print(json.dumps({
        "config": a.preset, "batch_size": b, "steps": a.steps, "threads": a.threads,
        "first_step_ms": first, "step_median_ms": q(0.5), "step_min_ms": q(0.0), "step_p90_ms": q(0.9),
        "samples_per_s": b * 1e3 / q(0.5),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "torch": torch.__version__,
        # The ATen kernels in use (ATEN_CPU_CAPABILITY caps them; ONEDNN_MAX_CPU_ISA caps oneDNN's,
        # MKL_ENABLE_INSTRUCTIONS MKL's SGEMM, which runs the linear layers).
        "isa": torch.backends.cpu.get_cpu_capability(),
        "onednn_max_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", "native"),
        "mkl_instructions": os.environ.get("MKL_ENABLE_INSTRUCTIONS", "native"),
    }))


if __name__ == "__main__":
    main()
