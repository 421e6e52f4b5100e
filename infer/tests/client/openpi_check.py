#!/usr/bin/env python3
"""Drives `act-infer serve` with the real openpi-client (pinned by infer/setup-client.sh) and checks
its actions against LeRobot's, recorded in the fixtures. Prints one JSON line; exits 1 on mismatch.

    python openpi_check.py URL CASE ENCODING
    CASE: state-chunk | state-step-ensemble | state-step-queue | vision-chunk | vision-step-ensemble
    ENCODING: uint8 (HxWx3, as a camera gives it) | float32 (3xHxW in [0, 1])
"""

import json
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file
from openpi_client import websocket_client_policy

FIXTURES = Path(__file__).resolve().parents[3] / "tests" / "fixtures"
TOL = 1e-4


def main() -> int:
    url, case, encoding = sys.argv[1], sys.argv[2], sys.argv[3]
    client = websocket_client_policy.WebsocketClientPolicy(host=url)
    meta = client.get_server_metadata()
    assert meta["policy_type"] == "act", meta
    kind, mode = case.split("-", 1)
    if kind == "state":
        rec = load_file(str(FIXTURES / "policy_state" / "rollout.safetensors"))
        if mode == "chunk":
            inp = load_file(str(FIXTURES / "policy_state" / "predict_input.safetensors"))
            obs = [{k: v[i] for k, v in inp.items()} for i in range(3)]
            expected = rec["predict.actions"]
        else:
            obs = [{"observation.state": rec[f"obs.{i}.observation.state"],
                    "observation.environment_state": rec[f"obs.{i}.observation.environment_state"]}
                   for i in range(25)]
            expected = rec["ensemble.actions" if mode == "step-ensemble" else "queue.actions"]
    else:
        rec = load_file(str(FIXTURES / "policy_vision" / "serve.safetensors"))
        cam = "observation.images.top"
        obs = []
        for i in range(12):
            frame = rec[f"obs.{i}.{cam}"]
            if encoding == "float32":
                frame = (frame.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0))
            obs.append({"observation.state": rec[f"obs.{i}.observation.state"], cam: frame})
        expected = rec["chunk.actions" if mode == "chunk" else "ensemble.actions"]

    want_key = "actions" if mode == "chunk" else "action"
    assert meta["mode"] == ("chunk" if mode == "chunk" else "step"), meta["mode"]
    assert meta["action"]["key"] == want_key, meta["action"]
    for k in obs[0]:
        assert k in meta["input_features"], (k, meta["input_features"].keys())
    if mode != "chunk":
        client.infer({"reset": True})
    worst = 0.0
    for i, o in enumerate(obs):
        reply = client.infer(o)
        got = reply[want_key]
        assert isinstance(got, np.ndarray) and got.dtype == np.float32, type(got)
        assert set(reply["server_timing"]) >= {"infer_ms", "decode_ms", "total_ms"}, reply["server_timing"]
        assert got.shape == expected[i].shape, (got.shape, expected[i].shape)
        worst = max(worst, float(np.abs(got - expected[i]).max()))
    print(json.dumps({"case": case, "encoding": encoding, "requests": len(obs), "max_abs_diff": worst,
                      "metadata": {k: meta[k] for k in ("mode", "chunk_size", "act_rs_version")}}))
    return 0 if worst <= TOL else 1


if __name__ == "__main__":
    sys.exit(main())
