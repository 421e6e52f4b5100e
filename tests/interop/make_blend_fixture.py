#!/usr/bin/env python3
"""Records the ACT guide's `ACTInferenceLoop` (section 6) for act-infer's blend test (NumPy only).

    python3 tests/interop/make_blend_fixture.py

The class below is the guide's, transcribed with the policy call replaced by the next of a list of
random chunks (the guide's torch/cuda lines only move tensors). tests/fixtures/blend_loop.json holds,
per case, query_freq, temporal_temp, chunk_size, the chunks handed out in order, and the actions the
loop returned.
"""

import json
from collections import deque
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "blend_loop.json"


class ACTInferenceLoop:
    def __init__(self, policy, chunk_size=50, temporal_temp=10.0, query_freq=5):
        self.policy = policy
        self.chunk_size = chunk_size
        self.temporal_temp = temporal_temp
        self.query_freq = query_freq  # re-query every N steps
        self.action_queue = deque(maxlen=chunk_size)
        self.step_count = 0

    def get_action(self, images, qpos):
        """Returns a single action with temporal ensembling."""
        if self.step_count % self.query_freq == 0:
            chunk = self.policy(images, qpos)  # (chunk_size, action_dim)
            self.action_queue.append({"actions": chunk, "generated_at": self.step_count})

        action = np.zeros_like(self.action_queue[0]["actions"][0])
        total_weight = 0.0
        for entry in self.action_queue:
            offset = self.step_count - entry["generated_at"]
            if offset < self.chunk_size:
                weight = np.exp(-offset / self.temporal_temp)
                action += weight * entry["actions"][offset]
                total_weight += weight

        action /= total_weight
        self.step_count += 1
        return action


def case(rng, chunk_size, query_freq, temp, steps, dim):
    chunks = [rng.standard_normal((chunk_size, dim)).astype(np.float32) for _ in range(steps)]
    handed = []

    def policy(_images, _qpos):
        c = chunks[len(handed)]
        handed.append(c)
        return c

    loop = ACTInferenceLoop(policy, chunk_size=chunk_size, temporal_temp=temp, query_freq=query_freq)
    actions = [loop.get_action(None, None) for _ in range(steps)]
    return {
        "chunk_size": chunk_size,
        "query_freq": query_freq,
        "temporal_temp": temp,
        "chunks": [c.tolist() for c in handed],
        "actions": [a.astype(np.float64).tolist() for a in actions],
    }


def main():
    rng = np.random.default_rng(7)
    cases = [
        case(rng, 10, 3, 10.0, 40, 4),  # overlapping chunks, the deque full after 10 queries
        case(rng, 8, 1, 2.0, 30, 3),  # a query every step
        case(rng, 6, 6, 5.0, 20, 2),  # no overlap: plain chunk execution
    ]
    OUT.write_text(json.dumps({"numpy": np.__version__, "cases": cases}))
    print("wrote", OUT)


if __name__ == "__main__":
    main()
