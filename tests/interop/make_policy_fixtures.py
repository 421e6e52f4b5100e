#!/usr/bin/env python3
"""Records LeRobot's policy runtime for act-infer's parity tests (no torch in CI).

    /tmp/lerobot-venv/bin/python tests/interop/make_policy_fixtures.py

- tests/fixtures/policy_state/: a LeRobot checkpoint directory written by `save_pretrained`
  (config.json, model.safetensors, policy_{pre,post}processor*.json/.safetensors) for a small
  state-only ACT (joint state 14 + environment state 7, chunk 10, dim 64), random weights and
  stats; rollout.safetensors holds 25 raw observations and the actions LeRobot's full pipeline
  (preprocessor -> select_action -> postprocessor) returned for them: `queue.actions` with
  n_action_steps 4, `ensemble.actions` with temporal_ensemble_coeff 0.01 (n_action_steps 1);
  predict_input.safetensors is a batch of 3 raw observations and `predict.actions` the chunks
  LeRobot predicted for them (preprocessor -> predict_action_chunk -> postprocessor).
- tests/fixtures/ensembler.safetensors: ACTTemporalEnsembler(0.01, 10) fed 30 random chunks
  [1, 10, 14]; `chunks` and the `actions` it returned.
"""

from pathlib import Path

import torch
from safetensors.torch import save_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy, ACTTemporalEnsembler
from lerobot.policies.factory import make_pre_post_processors

OUT = Path(__file__).resolve().parent.parent / "fixtures"


def config(**kw) -> ACTConfig:
    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(7,)),
    }
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    return ACTConfig(input_features=inputs, output_features=outputs, chunk_size=10, dim_model=64, n_heads=2,
                     dim_feedforward=128, n_encoder_layers=2, n_vae_encoder_layers=2, latent_dim=8,
                     pretrained_backbone_weights=None, device="cpu", **kw)


def main() -> None:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    stats = {
        "observation.state": {"mean": torch.randn(14, generator=g), "std": torch.rand(14, generator=g) + 0.5},
        "observation.environment_state": {"mean": torch.randn(7, generator=g), "std": torch.rand(7, generator=g) + 0.5},
        "action": {"mean": torch.randn(14, generator=g), "std": torch.rand(14, generator=g) + 0.5},
    }
    for s in stats.values():
        s["min"] = s["mean"] - 2 * s["std"]
        s["max"] = s["mean"] + 2 * s["std"]
    obs = [{"observation.state": torch.randn(14, generator=g), "observation.environment_state": torch.randn(7, generator=g)}
           for _ in range(25)]
    rollout = {f"obs.{i}.{k}": v for i, o in enumerate(obs) for k, v in o.items()}
    d = OUT / "policy_state"
    d.mkdir(parents=True, exist_ok=True)
    weights = None
    for mode, kw in [("queue", {"n_action_steps": 4}), ("ensemble", {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01})]:
        cfg = config(**kw)
        policy = ACTPolicy(cfg)
        if weights is None:
            weights = policy.state_dict()
        policy.load_state_dict(weights)
        pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
        if mode == "queue":
            policy.save_pretrained(d)
            pre.save_pretrained(d)
            post.save_pretrained(d)
            # A batch for `act-infer predict`: raw observations, LeRobot's unnormalized chunks.
            pb = {"observation.state": torch.randn(3, 14, generator=g),
                  "observation.environment_state": torch.randn(3, 7, generator=g)}
            policy.eval()
            with torch.no_grad():
                rollout["predict.actions"] = post(policy.predict_action_chunk(pre(dict(pb))))
            save_file({k: v.contiguous() for k, v in pb.items()}, str(d / "predict_input.safetensors"))
        policy.eval()
        policy.reset()
        acts = []
        with torch.no_grad():
            for o in obs:
                a = post(policy.select_action(pre(dict(o))))
                acts.append(a.reshape(-1))
        rollout[f"{mode}.actions"] = torch.stack(acts)
    save_file({k: v.contiguous() for k, v in rollout.items()}, str(d / "rollout.safetensors"))

    ens = ACTTemporalEnsembler(0.01, 10)
    chunks = torch.randn(30, 1, 10, 14, generator=g)
    out = torch.stack([ens.update(c.clone()) for c in chunks])
    save_file({"chunks": chunks.contiguous(), "actions": out.contiguous()}, str(OUT / "ensembler.safetensors"))
    print("wrote", d, OUT / "ensembler.safetensors")


if __name__ == "__main__":
    main()
