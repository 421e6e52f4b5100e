#!/usr/bin/env python3
"""The floor any Python policy server pays: a websocket + msgpack server with no model, in the
shape of openpi's (the `websockets` package's asyncio server, openpi-client's msgpack_numpy). It
decodes each observation into numpy arrays and answers a zero chunk of the policy's shape, so
`act-infer serve-bench` can drive it exactly as it drives `act-infer serve`.

    infer/.client-venv/bin/python tests/interop/echo_server.py --preset state-only --port 8100

The metadata frame follows act-infer serve's (what serve-bench reads). No model runs here, so
`server_timing.infer_ms` is 0 and serve-bench's overhead is the whole request.
"""

import argparse
import asyncio
import time

import numpy as np
import websockets.asyncio.server as server
from openpi_client import msgpack_numpy

PRESETS = {  # LeRobot's ACT defaults: chunk 100, action 14, state 14
    "state-only": {"observation.state": [14], "observation.environment_state": [7]},
    "aloha96x128": {"observation.state": [14], "observation.images.top": [3, 96, 128]},
    "aloha": {"observation.state": [14], "observation.images.top": [3, 480, 640]},
}


def metadata(inputs, chunk, action_dim):
    feats = {}
    for k, shape in inputs.items():
        feats[k] = {"type": "VISUAL" if len(shape) == 3 else "STATE", "shape": shape, "accepts": []}
    return {
        "policy_type": "act", "server": "python-echo", "act_rs_version": "none", "checkpoint": "none",
        "mode": "chunk", "execution": None, "chunk_size": chunk, "n_action_steps": chunk,
        "input_features": feats, "action": {"key": "actions", "shape": [chunk, action_dim], "dtype": "<f4"},
        "max_message_bytes": 0, "max_frame_pixels": 1920 * 1080,
    }


async def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=PRESETS, default="state-only")
    ap.add_argument("--port", type=int, default=8100, help="0 picks a free port")
    a = ap.parse_args()
    chunk, dim = 100, 14
    meta = metadata(PRESETS[a.preset], chunk, dim)
    actions = np.zeros((chunk, dim), np.float32)
    packer = msgpack_numpy.Packer()

    async def handler(ws):
        await ws.send(packer.pack(meta))
        async for frame in ws:
            t0 = time.monotonic()
            obs = msgpack_numpy.unpackb(frame)
            assert isinstance(obs, dict)
            decode = (time.monotonic() - t0) * 1e3
            reply = {"actions": actions, "server_timing": {"infer_ms": 0.0, "decode_ms": decode,
                                                           "total_ms": (time.monotonic() - t0) * 1e3}}
            await ws.send(packer.pack(reply))

    async with server.serve(handler, "127.0.0.1", a.port, compression=None, max_size=None) as s:
        port = next(iter(s.sockets)).getsockname()[1]
        print(f"listening on ws://127.0.0.1:{port}", flush=True)
        await s.serve_forever()


if __name__ == "__main__":
    asyncio.run(main())
