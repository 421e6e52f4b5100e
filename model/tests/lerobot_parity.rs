//! act-model against LeRobot's ACT on the fixtures tests/interop/make_model_fixtures.py recorded:
//! inference actions within 1e-4; in training mode (dropout 0, LeRobot's VAE noise injected)
//! mu, log_sigma_x2, l1, kld within 1e-4 and the gradients of named parameters within 1e-3
//! relative; a model saved by act-rs reloads to the same actions.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_model::loss::act_loss;
use act_model::weights::{Named, read_safetensors_f32, write_safetensors_f32};
use act_model::{Act, ActConfig, ActInput};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use safetensors::SafeTensors;

fn fixture(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(format!("act_{case}"))
}

struct Io(BTreeMap<String, (Vec<usize>, Vec<f32>, bool)>);

impl Io {
    fn read(path: &Path) -> Self {
        let bytes = std::fs::read(path).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut m = BTreeMap::new();
        for (k, v) in st.tensors() {
            let (data, is_bool) = match v.dtype() {
                safetensors::Dtype::F32 => (
                    v.data()
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                    false,
                ),
                safetensors::Dtype::BOOL => (v.data().iter().map(|&b| b as f32).collect(), true),
                d => panic!("{k}: {d:?}"),
            };
            m.insert(k, (v.shape().to_vec(), data, is_bool));
        }
        Self(m)
    }
    fn f<const D: usize>(&self, k: &str, device: &Device) -> Tensor<D> {
        let (s, v, _) = &self.0[k];
        Tensor::from_data(TensorData::new(v.clone(), s.clone()), device)
    }
    fn b(&self, k: &str, device: &Device) -> Tensor<2, Bool> {
        let (s, v, _) = &self.0[k];
        Tensor::from_data(
            TensorData::new(
                v.iter().map(|&x| x != 0.0).collect::<Vec<bool>>(),
                s.clone(),
            ),
            device,
        )
    }
    fn vals(&self, k: &str) -> &[f32] {
        &self.0[k].1
    }
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn rel(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
    num / den.max(1e-12)
}

/// LeRobot's full state dict for `case`: the fixture file, plus the generated backbone.
fn weights_file(case: &str, model: &Act, dir: &Path) -> PathBuf {
    let src = fixture(case).join("model.safetensors");
    if model.backbone.is_none() {
        return src;
    }
    let mut all: Named = read_safetensors_f32(&src).unwrap();
    let names: Vec<(String, Vec<usize>)> = model
        .lerobot_state_dict()
        .into_iter()
        .filter(|(k, _)| k.starts_with("model.backbone."))
        .map(|(k, (s, _))| (k, s))
        .collect();
    for (k, (name, shape)) in names.into_iter().enumerate() {
        let v = act_model::weights::fixture_backbone_value(&name, &shape, k);
        all.insert(name, (shape, v));
    }
    let path = dir.join("full.safetensors");
    write_safetensors_f32(&path, &all, None).unwrap();
    path
}

fn load(case: &str, device: &Device, tmp: &Path) -> (Act, Io) {
    let cfg: ActConfig =
        serde_json::from_str(&std::fs::read_to_string(fixture(case).join("config.json")).unwrap())
            .unwrap();
    let mut model = Act::new(&cfg, device).unwrap();
    let w = weights_file(case, &model, tmp);
    model.load_lerobot(&w).unwrap();
    (model, Io::read(&fixture(case).join("io.safetensors")))
}

fn input(io: &Io, cfg: &ActConfig, device: &Device, with_actions: bool) -> ActInput {
    ActInput {
        state: cfg
            .features
            .state_dim
            .map(|_| io.f("batch.observation.state", device)),
        env_state: cfg
            .features
            .env_state_dim
            .map(|_| io.f("batch.observation.environment_state", device)),
        images: cfg
            .features
            .cameras
            .iter()
            .map(|c| io.f(&format!("batch.{c}"), device))
            .collect(),
        action: with_actions.then(|| io.f("batch.action", device)),
        action_is_pad: with_actions.then(|| io.b("batch.action_is_pad", device)),
    }
}

fn check_case(case: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let (model, io) = load(case, &device, tmp.path());
    let cfg = model.config.clone();

    // Inference: latent zero, no VAE.
    let out = model
        .forward(&input(&io, &cfg, &device, false), false, None)
        .unwrap();
    let err = max_abs(&values(out.actions.clone()), io.vals("infer.actions"));
    eprintln!("{case}: inference max abs err {err:.2e}");
    assert!(err <= 1e-4, "{case}: inference actions differ by {err}");

    // Round trip: save in LeRobot's names, load into a fresh model, same actions.
    let saved = tmp.path().join("model.safetensors");
    model.save_lerobot(&saved).unwrap();
    let mut again = Act::new(&cfg, &device).unwrap();
    again.load_lerobot(&saved).unwrap();
    let out2 = again
        .forward(&input(&io, &cfg, &device, false), false, None)
        .unwrap();
    assert_eq!(
        values(out2.actions),
        values(out.actions),
        "{case}: reloaded model differs"
    );

    // Prepared for inference (batch norms folded, the decoder's self-attention precomputed).
    again.prepare_inference().unwrap();
    assert_eq!(
        again.cpu_trunk.is_some(),
        !cfg.features.cameras.is_empty(),
        "{case}: on the CPU a prepared vision model runs our own trunk"
    );
    let out3 = again
        .forward(&input(&io, &cfg, &device, false), false, None)
        .unwrap();
    let err = max_abs(&values(out3.actions), io.vals("infer.actions"));
    eprintln!("{case}: prepared inference max abs err {err:.2e}");
    assert!(err <= 1e-4, "{case}: prepared actions differ by {err}");

    // Training mode on an autodiff device, LeRobot's noise injected.
    let ad = Device::flex().autodiff();
    let (model, io) = load(case, &ad, tmp.path());
    let inp = input(&io, &cfg, &ad, true);
    let out = model.forward(&inp, true, Some(io.f("noise", &ad))).unwrap();
    let latent = out.latent.clone().expect("the VAE ran");
    for (name, got) in [
        ("train.actions", values(out.actions.clone())),
        ("train.mu", values(latent.mu.clone())),
        ("train.log_sigma_x2", values(latent.log_sigma_x2.clone())),
    ] {
        let err = max_abs(&got, io.vals(name));
        eprintln!("{case}: {name} max abs err {err:.2e}");
        assert!(err <= 1e-4, "{case}: {name} differs by {err}");
    }
    let loss = act_loss(
        io.f("batch.action", &ad),
        out.actions,
        io.b("batch.action_is_pad", &ad),
        Some(&latent),
        cfg.kl_weight,
    );
    for (name, got) in [
        ("train.l1", values(loss.l1.clone())),
        ("train.kld", values(loss.kld.clone().unwrap())),
        ("train.loss", values(loss.loss.clone())),
    ] {
        let err = max_abs(&got, io.vals(name));
        assert!(err <= 1e-4, "{case}: {name} {got:?} vs {:?}", io.vals(name));
    }
    // The KL act-train doctor reports, against LeRobot's `mean_kld` (its kld_loss).
    let kl = values(act_model::loss::kl_divergence(&latent))[0] as f64;
    let want = io.vals("train.kld")[0] as f64;
    assert!(
        ((kl - want) / want.abs().max(1e-12)).abs() <= 1e-4,
        "{case}: KL {kl} vs LeRobot's mean_kld {want}"
    );
    let grads = loss.loss.backward();
    let g1 = |t: Tensor<1>| values(t.grad(&grads).expect("has a gradient"));
    let lin_t = |l: &burn::nn::Linear| -> Vec<f32> {
        let [i, o] = l.weight.dims();
        let g = l.weight.val().grad(&grads).expect("grad").transpose();
        let v = values(g);
        assert_eq!(v.len(), i * o);
        v
    };
    let enc0 = &model.encoder.layers[0];
    let packed: Vec<f32> = [
        &enc0.self_attn.query,
        &enc0.self_attn.key,
        &enc0.self_attn.value,
    ]
    .iter()
    .flat_map(|l| lin_t(l))
    .collect();
    let g2 = |t: Tensor<2>| values(t.grad(&grads).expect("has a gradient"));
    let vae = model.vae.as_ref().unwrap();
    let vae1 = &vae.encoder.layers[1];
    let vae1_packed: Vec<f32> = [
        &vae1.self_attn.query,
        &vae1.self_attn.key,
        &vae1.self_attn.value,
    ]
    .iter()
    .flat_map(|l| lin_t(l))
    .collect();
    let dec0 = &model.decoder.layers[0].self_attn;
    let dec0_bias: Vec<f32> = [&dec0.query, &dec0.key, &dec0.value]
        .iter()
        .flat_map(|l| g1(l.bias.as_ref().unwrap().val()))
        .collect();
    let checks: Vec<(&str, Vec<f32>)> = vec![
        ("model.decoder.layers.0.self_attn.in_proj_bias", dec0_bias),
        (
            "model.decoder_pos_embed.weight",
            g2(model.decoder_pos_embed.weight.val()),
        ),
        (
            "model.vae_encoder.layers.0.linear1.weight",
            lin_t(&vae.encoder.layers[0].ff.linear1),
        ),
        (
            "model.vae_encoder.layers.1.self_attn.in_proj_weight",
            vae1_packed,
        ),
        (
            "model.vae_encoder.layers.1.self_attn.out_proj.weight",
            lin_t(&vae1.self_attn.output),
        ),
        (
            "model.vae_encoder.layers.1.linear2.weight",
            lin_t(&vae1.ff.linear2),
        ),
        (
            "model.vae_encoder.layers.1.norm1.weight",
            g1(vae1.norm1.gamma.val()),
        ),
        (
            "model.vae_encoder.layers.1.norm2.bias",
            g1(vae1.norm2.beta.as_ref().unwrap().val()),
        ),
        (
            "model.vae_encoder_cls_embed.weight",
            g2(vae.cls_embed.weight.val()),
        ),
        ("model.action_head.weight", lin_t(&model.action_head)),
        (
            "model.encoder.layers.0.linear1.weight",
            lin_t(&enc0.ff.linear1),
        ),
        ("model.encoder.layers.0.self_attn.in_proj_weight", packed),
        (
            "model.decoder.layers.0.multihead_attn.out_proj.weight",
            lin_t(&model.decoder.layers[0].multihead_attn.output),
        ),
        (
            "model.vae_encoder_latent_output_proj.weight",
            lin_t(&model.vae.as_ref().unwrap().latent_output_proj),
        ),
        (
            "model.encoder_latent_input_proj.bias",
            g1(model.encoder_latent_input_proj.bias.as_ref().unwrap().val()),
        ),
    ];
    for (name, got) in checks {
        let r = rel(&got, io.vals(&format!("grad.{name}")));
        eprintln!("{case}: grad {name} rel err {r:.2e}");
        assert!(
            r <= 1e-3,
            "{case}: gradient of {name} off by {r} (relative)"
        );
    }
}

#[test]
fn state_only_model_matches_lerobot() {
    check_case("state");
}

#[test]
fn vision_model_matches_lerobot() {
    check_case("vision");
}

#[test]
fn default_aloha_config_has_lerobots_parameter_count() {
    let f = act_model::ActFeatures {
        state_dim: Some(14),
        env_state_dim: None,
        cameras: vec!["observation.images.top".into()],
        action_dim: 14,
    };
    let model = Act::new(&ActConfig::new(f), &Device::flex()).unwrap();
    let sd = model.lerobot_state_dict();
    // reference/lerobot_act_state_dict.txt: `P name (shape)` for parameters, `B` for buffers.
    let reference = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/lerobot_act_state_dict.txt"),
    )
    .unwrap();
    let mut expected = BTreeMap::new();
    for line in reference
        .lines()
        .filter(|l| l.starts_with("P ") || l.starts_with("B "))
    {
        let mut parts = line.splitn(3, ' ');
        let (tag, name, shape) = (
            parts.next().unwrap(),
            parts.next().unwrap(),
            parts.next().unwrap(),
        );
        let shape: Vec<usize> = shape
            .trim_matches(|c| c == '(' || c == ')')
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse().unwrap())
            .collect();
        expected.insert(name.to_string(), (tag == "P", shape));
    }
    assert_eq!(
        sd.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>(),
        "state dict names"
    );
    assert_eq!(sd.len(), 234);
    let mut params = 0;
    for (name, (shape, _)) in &sd {
        let (is_param, want) = &expected[name];
        assert_eq!(shape, want, "{name}");
        if *is_param {
            params += shape.iter().product::<usize>();
        }
    }
    assert_eq!(params, 51_613_582, "LeRobot's parameter count");
    // And it produces [B, 100, 14] from one 480x640 camera.
    let device = Device::flex();
    let input = ActInput {
        state: Some(Tensor::zeros([1, 14], &device)),
        env_state: None,
        images: vec![Tensor::zeros([1, 3, 480, 640], &device)],
        action: None,
        action_is_pad: None,
    };
    assert_eq!(
        model.forward(&input, false, None).unwrap().actions.dims(),
        [1, 100, 14]
    );
}

#[test]
fn original_act_checkpoint_loads_with_the_unused_decoder_layers_dropped() {
    let device = Device::flex();
    let cfg: ActConfig = serde_json::from_str(
        &std::fs::read_to_string(fixture("state").join("config.json")).unwrap(),
    )
    .unwrap();
    let mut model = Act::new(&cfg, &device).unwrap();
    let dropped = model
        .load_original_act(&fixture("state").join("original_act.ckpt"))
        .unwrap();
    assert!(
        dropped.iter().any(|k| k == "model.is_pad_head.weight"),
        "{dropped:?}"
    );
    let layers: std::collections::BTreeSet<&str> = dropped
        .iter()
        .filter_map(|k| k.strip_prefix("model.transformer.decoder.layers."))
        .filter_map(|k| k.split('.').next())
        .collect();
    assert_eq!(
        layers.into_iter().collect::<Vec<_>>(),
        vec!["1", "2", "3", "4", "5", "6"]
    );
    let io = Io::read(&fixture("state").join("io.safetensors"));
    let out = model
        .forward(&input(&io, &cfg, &device, false), false, None)
        .unwrap();
    let err = max_abs(&values(out.actions), io.vals("infer.actions"));
    assert!(
        err <= 1e-4,
        "original-layout weights give other actions ({err})"
    );
}

#[test]
fn weight_errors_name_the_tensor() {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let cfg: ActConfig = serde_json::from_str(
        &std::fs::read_to_string(fixture("state").join("config.json")).unwrap(),
    )
    .unwrap();
    let model = Act::new(&cfg, &device).unwrap();
    let write = |named: &Named, name: &str| -> PathBuf {
        let p = tmp.path().join(name);
        write_safetensors_f32(&p, named, None).unwrap();
        p
    };
    let good = model.lerobot_state_dict();
    let mut missing = good.clone();
    missing.remove("model.action_head.bias");
    let mut shaped = good.clone();
    shaped.insert(
        "model.decoder_pos_embed.weight".into(),
        (vec![7, 64], vec![0.0; 7 * 64]),
    );
    let mut extra = good.clone();
    extra.insert("model.surprise.weight".into(), (vec![2], vec![0.0; 2]));
    for (named, file, needle) in [
        (
            missing,
            "missing.safetensors",
            "missing tensor `model.action_head.bias`",
        ),
        (
            shaped,
            "shaped.safetensors",
            "`model.decoder_pos_embed.weight` has shape [7, 64], expected [10, 64]",
        ),
        (
            extra,
            "extra.safetensors",
            "unexpected tensors [\"model.surprise.weight\"]",
        ),
    ] {
        let mut m = Act::new(&cfg, &device).unwrap();
        let e = m
            .load_lerobot(&write(&named, file))
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle) && e.contains(file), "{e}");
    }
}

#[test]
fn frozen_batch_norm_gets_no_gradient_and_the_convolutions_do() {
    let tmp = tempfile::tempdir().unwrap();
    let ad = Device::flex().autodiff();
    let (model, io) = load("vision", &ad, tmp.path());
    let cfg = model.config.clone();
    let out = model
        .forward(&input(&io, &cfg, &ad, true), true, Some(io.f("noise", &ad)))
        .unwrap();
    let grads = out.actions.sum().backward();
    let bb = model.backbone.as_ref().unwrap();
    assert!(
        bb.conv1.weight.val().grad(&grads).is_some(),
        "convolutions train"
    );
    assert!(bb.layer4[0].conv2.weight.val().grad(&grads).is_some());
    for t in [
        bb.bn1.weight.val(),
        bb.bn1.bias.val(),
        bb.bn1.running_mean.val(),
        bb.layer4[1].bn2.weight.val(),
    ] {
        assert!(t.grad(&grads).is_none(), "frozen batch norm must not train");
    }
}
