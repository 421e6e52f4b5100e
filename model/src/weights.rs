//! `model.safetensors` under LeRobot's exact parameter names and shapes, both ways. PyTorch's
//! packed attention `in_proj_weight`/`in_proj_bias` are split into burn's query/key/value (and
//! packed again on save), Linear weights are transposed (PyTorch `[out, in]`, burn `[in, out]`),
//! LayerNorm's weight/bias are burn's gamma/beta, and the frozen batch-norm buffers are kept.
//! Errors name the missing, unexpected or mis-shaped tensor.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use burn::module::Param;
use burn::nn::attention::MultiHeadAttention;
use burn::nn::conv::Conv2d;
use burn::nn::{Embedding, LayerNorm, Linear};
use burn::tensor::{Device, Tensor, TensorData};

use crate::ModelError;
use crate::act::Act;
use crate::backbone::{BasicBlock, FrozenBatchNorm2d, ResNet18};
use crate::cvae::VaeEncoder;
use crate::transformer::{Decoder, DecoderLayer, Encoder, EncoderLayer};

/// Named f32 tensors read from a safetensors file, handed out once each.
pub struct TensorMap {
    file: PathBuf,
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    taken: BTreeSet<String>,
    device: Device,
}

impl TensorMap {
    pub fn read(path: &Path, device: &Device) -> Result<Self, ModelError> {
        let tensors = read_safetensors_f32(path)?;
        Ok(Self {
            file: path.to_path_buf(),
            tensors,
            taken: BTreeSet::new(),
            device: device.clone(),
        })
    }

    /// Reads a PyTorch `.pth`/`.ckpt` (zip or legacy pickle) through burn-store's reader,
    /// renaming each key with `rename` (None drops it). f32 and f64 tensors are accepted.
    pub fn read_pytorch(
        path: &Path,
        device: &Device,
        rename: impl Fn(&str) -> Option<String>,
    ) -> Result<Self, ModelError> {
        use burn::store::pytorch_reader::{DType, PytorchReader};
        let reader = PytorchReader::new(path).map_err(|e| {
            ModelError::Weights(format!(
                "{}: not a readable PyTorch checkpoint: {e}",
                path.display()
            ))
        })?;
        let mut tensors = BTreeMap::new();
        for (name, t) in reader.tensors() {
            let Some(new) = rename(name) else { continue };
            let bytes = t
                .read()
                .map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))?;
            let data: Vec<f32> = match t.dtype() {
                DType::F32 => bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                DType::F64 => bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_ne_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                    .collect(),
                other => {
                    return Err(ModelError::Weights(format!(
                        "{}: `{name}` is {other:?}, expected f32 or f64",
                        path.display()
                    )));
                }
            };
            tensors.insert(new, (t.shape().to_vec(), data));
        }
        Ok(Self {
            file: path.to_path_buf(),
            tensors,
            taken: BTreeSet::new(),
            device: device.clone(),
        })
    }

    fn take<const D: usize>(
        &mut self,
        name: &str,
        shape: [usize; D],
    ) -> Result<Tensor<D>, ModelError> {
        let (s, v) = self.tensors.get(name).ok_or_else(|| {
            ModelError::Weights(format!(
                "{}: missing tensor `{name}` (expected shape {shape:?})",
                self.file.display()
            ))
        })?;
        if s.as_slice() != shape.as_slice() {
            return Err(ModelError::Weights(format!(
                "{}: `{name}` has shape {s:?}, expected {shape:?}",
                self.file.display()
            )));
        }
        self.taken.insert(name.to_string());
        Ok(Tensor::from_data(
            TensorData::new(v.clone(), shape),
            &self.device,
        ))
    }

    /// Names in the file that nothing took, ignoring the prefixes given (e.g. legacy normalization
    /// buffers).
    pub fn unexpected(&self, ignore: &[&str]) -> Vec<String> {
        self.tensors
            .keys()
            .filter(|k| !self.taken.contains(*k) && !ignore.iter().any(|p| k.starts_with(p)))
            .cloned()
            .collect()
    }
}

/// Named f32 tensors: name -> (shape, row-major data).
pub type Named = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Every tensor of a safetensors file as f32 (F32, or F64 narrowed); errors name the file and tensor.
pub fn read_safetensors_f32(path: &Path) -> Result<Named, ModelError> {
    let bytes =
        std::fs::read(path).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        ModelError::Weights(format!("{}: not a safetensors file: {e}", path.display()))
    })?;
    let mut out = Named::new();
    for (name, view) in st.tensors() {
        let d = view.data();
        let data: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            safetensors::Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            other => {
                return Err(ModelError::Weights(format!(
                    "{}: `{name}` is {other:?}, expected F32",
                    path.display()
                )));
            }
        };
        out.insert(name, (view.shape().to_vec(), data));
    }
    Ok(out)
}

/// Writes named f32 tensors as safetensors (with `metadata`), through a temporary file and a rename.
pub fn write_safetensors_f32(
    path: &Path,
    named: &Named,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<(), ModelError> {
    let bytes: Vec<(&String, &Vec<usize>, Vec<u8>)> = named
        .iter()
        .map(|(k, (s, v))| (k, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views = bytes
        .iter()
        .map(|(k, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, (*s).clone(), b)
                .map(|v| ((*k).clone(), v))
                .map_err(|e| ModelError::Weights(format!("`{k}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let data =
        safetensors::serialize(views, metadata).map_err(|e| ModelError::Weights(e.to_string()))?;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("tensors")
    ));
    std::fs::write(&tmp, data)
        .map_err(|e| ModelError::Weights(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))
}

fn put<const D: usize>(out: &mut Named, name: String, t: Tensor<D>) {
    let shape = t.dims().to_vec();
    let data = t
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap_or_default();
    out.insert(name, (shape, data));
}

/// A loaded tensor in row-major memory. The transposed and narrowed views loading makes would
/// otherwise stay views through training, and a matmul on a view sums in another order than on the
/// same values laid out contiguously: a resumed run would drift from the uninterrupted one by an ulp.
fn contiguous<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    let device = t.device();
    Tensor::from_data(t.into_data(), &device)
}

fn param<const D: usize>(t: Tensor<D>) -> Param<Tensor<D>> {
    Param::from_tensor(contiguous(t))
}

fn buffer<const D: usize>(t: Tensor<D>) -> Param<Tensor<D>> {
    Param::from_tensor(contiguous(t)).set_require_grad(false)
}

/// A module whose parameters have LeRobot names under a prefix.
pub trait LeRobotNamed {
    fn load(&mut self, w: &mut TensorMap, prefix: &str) -> Result<(), ModelError>;
    fn save(&self, out: &mut Named, prefix: &str);
}

impl LeRobotNamed for Linear {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let [i, o] = self.weight.dims();
        self.weight = param(w.take(&format!("{p}.weight"), [o, i])?.transpose());
        if self.bias.is_some() {
            self.bias = Some(param(w.take(&format!("{p}.bias"), [o])?));
        }
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        put(out, format!("{p}.weight"), self.weight.val().transpose());
        if let Some(b) = &self.bias {
            put(out, format!("{p}.bias"), b.val());
        }
    }
}

impl LeRobotNamed for LayerNorm {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let [d] = self.gamma.dims();
        self.gamma = param(w.take(&format!("{p}.weight"), [d])?);
        self.beta = Some(param(w.take(&format!("{p}.bias"), [d])?));
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        put(out, format!("{p}.weight"), self.gamma.val());
        if let Some(b) = &self.beta {
            put(out, format!("{p}.bias"), b.val());
        }
    }
}

impl LeRobotNamed for Embedding {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let [n, d] = self.weight.dims();
        self.weight = param(w.take(&format!("{p}.weight"), [n, d])?);
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        put(out, format!("{p}.weight"), self.weight.val());
    }
}

impl LeRobotNamed for Conv2d {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let shape = self.weight.dims();
        self.weight = param(w.take(&format!("{p}.weight"), shape)?);
        if let Some(b) = &self.bias {
            let [c] = b.dims();
            self.bias = Some(param(w.take(&format!("{p}.bias"), [c])?));
        }
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        put(out, format!("{p}.weight"), self.weight.val());
        if let Some(b) = &self.bias {
            put(out, format!("{p}.bias"), b.val());
        }
    }
}

impl LeRobotNamed for FrozenBatchNorm2d {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let [c] = self.weight.dims();
        self.weight = buffer(w.take(&format!("{p}.weight"), [c])?);
        self.bias = buffer(w.take(&format!("{p}.bias"), [c])?);
        self.running_mean = buffer(w.take(&format!("{p}.running_mean"), [c])?);
        self.running_var = buffer(w.take(&format!("{p}.running_var"), [c])?);
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        put(out, format!("{p}.weight"), self.weight.val());
        put(out, format!("{p}.bias"), self.bias.val());
        put(out, format!("{p}.running_mean"), self.running_mean.val());
        put(out, format!("{p}.running_var"), self.running_var.val());
    }
}

impl LeRobotNamed for MultiHeadAttention {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        let d = self.d_model;
        let packed = w.take(&format!("{p}.in_proj_weight"), [3 * d, d])?;
        let bias = w.take(&format!("{p}.in_proj_bias"), [3 * d])?;
        for (k, lin) in [&mut self.query, &mut self.key, &mut self.value]
            .into_iter()
            .enumerate()
        {
            lin.weight = param(packed.clone().narrow(0, k * d, d).transpose());
            lin.bias = Some(param(bias.clone().narrow(0, k * d, d)));
        }
        self.output.load(w, &format!("{p}.out_proj"))
    }
    fn save(&self, out: &mut Named, p: &str) {
        let ws: Vec<Tensor<2>> = [&self.query, &self.key, &self.value]
            .iter()
            .map(|l| l.weight.val().transpose())
            .collect();
        let bs: Vec<Tensor<1>> = [&self.query, &self.key, &self.value]
            .iter()
            .map(|l| {
                l.bias
                    .as_ref()
                    .map(|b| b.val())
                    .unwrap_or_else(|| Tensor::zeros([self.d_model], &l.weight.device()))
            })
            .collect();
        put(out, format!("{p}.in_proj_weight"), Tensor::cat(ws, 0));
        put(out, format!("{p}.in_proj_bias"), Tensor::cat(bs, 0));
        self.output.save(out, &format!("{p}.out_proj"));
    }
}

impl LeRobotNamed for EncoderLayer {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        self.self_attn.load(w, &format!("{p}.self_attn"))?;
        self.ff.linear1.load(w, &format!("{p}.linear1"))?;
        self.ff.linear2.load(w, &format!("{p}.linear2"))?;
        self.norm1.load(w, &format!("{p}.norm1"))?;
        self.norm2.load(w, &format!("{p}.norm2"))
    }
    fn save(&self, out: &mut Named, p: &str) {
        self.self_attn.save(out, &format!("{p}.self_attn"));
        self.ff.linear1.save(out, &format!("{p}.linear1"));
        self.ff.linear2.save(out, &format!("{p}.linear2"));
        self.norm1.save(out, &format!("{p}.norm1"));
        self.norm2.save(out, &format!("{p}.norm2"));
    }
}

impl LeRobotNamed for DecoderLayer {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        self.self_attn.load(w, &format!("{p}.self_attn"))?;
        self.multihead_attn
            .load(w, &format!("{p}.multihead_attn"))?;
        self.ff.linear1.load(w, &format!("{p}.linear1"))?;
        self.ff.linear2.load(w, &format!("{p}.linear2"))?;
        self.norm1.load(w, &format!("{p}.norm1"))?;
        self.norm2.load(w, &format!("{p}.norm2"))?;
        self.norm3.load(w, &format!("{p}.norm3"))
    }
    fn save(&self, out: &mut Named, p: &str) {
        self.self_attn.save(out, &format!("{p}.self_attn"));
        self.multihead_attn
            .save(out, &format!("{p}.multihead_attn"));
        self.ff.linear1.save(out, &format!("{p}.linear1"));
        self.ff.linear2.save(out, &format!("{p}.linear2"));
        self.norm1.save(out, &format!("{p}.norm1"));
        self.norm2.save(out, &format!("{p}.norm2"));
        self.norm3.save(out, &format!("{p}.norm3"));
    }
}

impl LeRobotNamed for Encoder {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.load(w, &format!("{p}.layers.{i}"))?;
        }
        if let Some(n) = &mut self.norm {
            n.load(w, &format!("{p}.norm"))?;
        }
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        for (i, l) in self.layers.iter().enumerate() {
            l.save(out, &format!("{p}.layers.{i}"));
        }
        if let Some(n) = &self.norm {
            n.save(out, &format!("{p}.norm"));
        }
    }
}

impl LeRobotNamed for Decoder {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.load(w, &format!("{p}.layers.{i}"))?;
        }
        self.norm.load(w, &format!("{p}.norm"))
    }
    fn save(&self, out: &mut Named, p: &str) {
        for (i, l) in self.layers.iter().enumerate() {
            l.save(out, &format!("{p}.layers.{i}"));
        }
        self.norm.save(out, &format!("{p}.norm"));
    }
}

impl LeRobotNamed for BasicBlock {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        self.conv1.load(w, &format!("{p}.conv1"))?;
        self.bn1.load(w, &format!("{p}.bn1"))?;
        self.conv2.load(w, &format!("{p}.conv2"))?;
        self.bn2.load(w, &format!("{p}.bn2"))?;
        if let Some(d) = &mut self.downsample {
            d.conv.load(w, &format!("{p}.downsample.0"))?;
            d.bn.load(w, &format!("{p}.downsample.1"))?;
        }
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        self.conv1.save(out, &format!("{p}.conv1"));
        self.bn1.save(out, &format!("{p}.bn1"));
        self.conv2.save(out, &format!("{p}.conv2"));
        self.bn2.save(out, &format!("{p}.bn2"));
        if let Some(d) = &self.downsample {
            d.conv.save(out, &format!("{p}.downsample.0"));
            d.bn.save(out, &format!("{p}.downsample.1"));
        }
    }
}

impl LeRobotNamed for ResNet18 {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        self.conv1.load(w, &format!("{p}.conv1"))?;
        self.bn1.load(w, &format!("{p}.bn1"))?;
        for (name, layer) in [
            ("layer1", &mut self.layer1),
            ("layer2", &mut self.layer2),
            ("layer3", &mut self.layer3),
            ("layer4", &mut self.layer4),
        ] {
            for (i, b) in layer.iter_mut().enumerate() {
                b.load(w, &format!("{p}.{name}.{i}"))?;
            }
        }
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        self.conv1.save(out, &format!("{p}.conv1"));
        self.bn1.save(out, &format!("{p}.bn1"));
        for (name, layer) in [
            ("layer1", &self.layer1),
            ("layer2", &self.layer2),
            ("layer3", &self.layer3),
            ("layer4", &self.layer4),
        ] {
            for (i, b) in layer.iter().enumerate() {
                b.save(out, &format!("{p}.{name}.{i}"));
            }
        }
    }
}

/// The VAE encoder's parts sit beside it in LeRobot (`vae_encoder_cls_embed`, ...).
impl LeRobotNamed for VaeEncoder {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        self.encoder.load(w, &format!("{p}.vae_encoder"))?;
        self.cls_embed
            .load(w, &format!("{p}.vae_encoder_cls_embed"))?;
        if let Some(l) = &mut self.robot_state_input_proj {
            l.load(w, &format!("{p}.vae_encoder_robot_state_input_proj"))?;
        }
        self.action_input_proj
            .load(w, &format!("{p}.vae_encoder_action_input_proj"))?;
        self.latent_output_proj
            .load(w, &format!("{p}.vae_encoder_latent_output_proj"))?;
        let shape = self.pos_enc.dims();
        self.pos_enc = buffer(w.take(&format!("{p}.vae_encoder_pos_enc"), shape)?);
        Ok(())
    }
    fn save(&self, out: &mut Named, p: &str) {
        self.encoder.save(out, &format!("{p}.vae_encoder"));
        self.cls_embed
            .save(out, &format!("{p}.vae_encoder_cls_embed"));
        if let Some(l) = &self.robot_state_input_proj {
            l.save(out, &format!("{p}.vae_encoder_robot_state_input_proj"));
        }
        self.action_input_proj
            .save(out, &format!("{p}.vae_encoder_action_input_proj"));
        self.latent_output_proj
            .save(out, &format!("{p}.vae_encoder_latent_output_proj"));
        put(out, format!("{p}.vae_encoder_pos_enc"), self.pos_enc.val());
    }
}

impl LeRobotNamed for Act {
    fn load(&mut self, w: &mut TensorMap, p: &str) -> Result<(), ModelError> {
        if let Some(v) = &mut self.vae {
            v.load(w, p)?;
        }
        if let Some(b) = &mut self.backbone {
            b.load(w, &format!("{p}.backbone"))?;
        }
        self.encoder.load(w, &format!("{p}.encoder"))?;
        self.decoder.load(w, &format!("{p}.decoder"))?;
        for (l, n) in [
            (
                &mut self.encoder_robot_state_input_proj,
                "encoder_robot_state_input_proj",
            ),
            (
                &mut self.encoder_env_state_input_proj,
                "encoder_env_state_input_proj",
            ),
        ] {
            if let Some(l) = l {
                l.load(w, &format!("{p}.{n}"))?;
            }
        }
        self.encoder_latent_input_proj
            .load(w, &format!("{p}.encoder_latent_input_proj"))?;
        if let Some(c) = &mut self.encoder_img_feat_input_proj {
            c.load(w, &format!("{p}.encoder_img_feat_input_proj"))?;
        }
        self.encoder_1d_feature_pos_embed
            .load(w, &format!("{p}.encoder_1d_feature_pos_embed"))?;
        self.decoder_pos_embed
            .load(w, &format!("{p}.decoder_pos_embed"))?;
        self.action_head.load(w, &format!("{p}.action_head"))
    }
    fn save(&self, out: &mut Named, p: &str) {
        if let Some(v) = &self.vae {
            v.save(out, p);
        }
        if let Some(b) = &self.backbone {
            b.save(out, &format!("{p}.backbone"));
        }
        self.encoder.save(out, &format!("{p}.encoder"));
        self.decoder.save(out, &format!("{p}.decoder"));
        for (l, n) in [
            (
                &self.encoder_robot_state_input_proj,
                "encoder_robot_state_input_proj",
            ),
            (
                &self.encoder_env_state_input_proj,
                "encoder_env_state_input_proj",
            ),
        ] {
            if let Some(l) = l {
                l.save(out, &format!("{p}.{n}"));
            }
        }
        self.encoder_latent_input_proj
            .save(out, &format!("{p}.encoder_latent_input_proj"));
        if let Some(c) = &self.encoder_img_feat_input_proj {
            c.save(out, &format!("{p}.encoder_img_feat_input_proj"));
        }
        self.encoder_1d_feature_pos_embed
            .save(out, &format!("{p}.encoder_1d_feature_pos_embed"));
        self.decoder_pos_embed
            .save(out, &format!("{p}.decoder_pos_embed"));
        self.action_head.save(out, &format!("{p}.action_head"));
    }
}

/// Legacy LeRobot checkpoints carry normalization buffers beside the model; they are not weights.
pub const LEGACY_NORMALIZATION: [&str; 3] = [
    "normalize_inputs.",
    "normalize_targets.",
    "unnormalize_outputs.",
];

impl Act {
    /// Loads LeRobot's `model.safetensors` (keys `model.*`) into this network. Every tensor must be
    /// there with its shape, and nothing else may be (but legacy normalization buffers).
    pub fn load_lerobot(&mut self, path: &Path) -> Result<(), ModelError> {
        let device = self.action_head.weight.device();
        let mut w = TensorMap::read(path, &device)?;
        self.load(&mut w, "model")?;
        let extra = w.unexpected(&LEGACY_NORMALIZATION);
        if !extra.is_empty() {
            return Err(ModelError::Weights(format!(
                "{}: unexpected tensors {extra:?}",
                path.display()
            )));
        }
        Ok(())
    }

    /// Every parameter and buffer under its LeRobot name.
    pub fn lerobot_state_dict(&self) -> Named {
        let mut out = Named::new();
        self.save(&mut out, "model");
        out
    }

    /// Writes `model.safetensors` the way LeRobot's `save_pretrained` does (atomically).
    pub fn save_lerobot(&self, path: &Path) -> Result<(), ModelError> {
        let meta = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
        write_safetensors_f32(path, &self.lerobot_state_dict(), Some(meta))
    }
}

/// torchvision's ResNet-18 key (`layer1.0.conv1.weight`, ...) as LeRobot's backbone key; the
/// classifier and the batch counters are dropped.
pub fn torchvision_key(k: &str) -> Option<String> {
    if k.starts_with("fc.") || k.ends_with("num_batches_tracked") {
        return None;
    }
    Some(format!("model.backbone.{k}"))
}

/// An original ACT repo (tonyzhaozh/act) key as LeRobot's key, or None for what LeRobot has no
/// place for: `is_pad_head`, and decoder layers 1-6 (built but never used by the original:
/// tonyzhaozh/act#25).
pub fn original_act_key(k: &str) -> Option<String> {
    let k = k.strip_prefix("model.").unwrap_or(k);
    if k.starts_with("is_pad_head.") || k.ends_with("num_batches_tracked") {
        return None;
    }
    if let Some(rest) = k.strip_prefix("transformer.decoder.layers.") {
        let (layer, tail) = rest.split_once('.')?;
        return (layer == "0").then(|| format!("model.decoder.layers.0.{tail}"));
    }
    const MAP: [(&str, &str); 14] = [
        ("transformer.encoder.", "encoder."),
        ("transformer.decoder.", "decoder."),
        ("encoder.", "vae_encoder."),
        ("backbones.0.0.body.", "backbone."),
        ("input_proj_robot_state.", "encoder_robot_state_input_proj."),
        ("input_proj.", "encoder_img_feat_input_proj."),
        ("query_embed.", "decoder_pos_embed."),
        ("cls_embed.", "vae_encoder_cls_embed."),
        ("encoder_action_proj.", "vae_encoder_action_input_proj."),
        ("encoder_joint_proj.", "vae_encoder_robot_state_input_proj."),
        ("latent_proj.", "vae_encoder_latent_output_proj."),
        ("latent_out_proj.", "encoder_latent_input_proj."),
        ("additional_pos_embed.", "encoder_1d_feature_pos_embed."),
        ("pos_table", "vae_encoder_pos_enc"),
    ];
    for (from, to) in MAP {
        if let Some(rest) = k.strip_prefix(from) {
            return Some(format!("model.{to}{rest}"));
        }
    }
    Some(format!("model.{k}"))
}

impl Act {
    /// A new network whose backbone starts from torchvision's ResNet-18 file when one is given
    /// (LeRobot's default is ImageNet weights); without it the backbone is random, and this says so.
    pub fn with_pretrained_backbone(
        config: &crate::ActConfig,
        device: &Device,
        resnet18: Option<&Path>,
    ) -> Result<Self, ModelError> {
        let mut model = Act::new(config, device)?;
        match (resnet18, model.backbone.is_some()) {
            (Some(p), true) => model.load_torchvision_backbone(p)?,
            (None, true) => tracing::warn!(
                "no ResNet-18 weight file given (resnet18-f37072fd.pth): the backbone starts from random init, not ImageNet"
            ),
            _ => {}
        }
        Ok(model)
    }

    /// Initializes the backbone from torchvision's ResNet-18 weight file (e.g.
    /// `resnet18-f37072fd.pth`, ImageNet), as LeRobot does with `pretrained_backbone_weights`.
    pub fn load_torchvision_backbone(&mut self, path: &Path) -> Result<(), ModelError> {
        let Some(backbone) = &mut self.backbone else {
            return Err(ModelError::Config(
                "this policy has no camera, so no backbone to initialize".into(),
            ));
        };
        let device = self.action_head.weight.device();
        let mut w = TensorMap::read_pytorch(path, &device, torchvision_key)?;
        backbone.load(&mut w, "model.backbone")?;
        let extra = w.unexpected(&[]);
        if !extra.is_empty() {
            return Err(ModelError::Weights(format!(
                "{}: unexpected tensors {extra:?}",
                path.display()
            )));
        }
        Ok(())
    }

    /// Loads a checkpoint of the original ACT repo (`policy_best.ckpt`). Returns the keys it
    /// dropped (decoder layers 1-6 and `is_pad_head`), which the caller should report.
    pub fn load_original_act(&mut self, path: &Path) -> Result<Vec<String>, ModelError> {
        use burn::store::pytorch_reader::PytorchReader;
        let device = self.action_head.weight.device();
        let all: Vec<String> = PytorchReader::new(path).map(|r| r.keys()).map_err(|e| {
            ModelError::Weights(format!(
                "{}: not a readable PyTorch checkpoint: {e}",
                path.display()
            ))
        })?;
        let dropped: Vec<String> = all
            .iter()
            .filter(|k| original_act_key(k).is_none())
            .cloned()
            .collect();
        let mut w = TensorMap::read_pytorch(path, &device, original_act_key)?;
        self.load(&mut w, "model")?;
        let extra = w.unexpected(&LEGACY_NORMALIZATION);
        if !extra.is_empty() {
            return Err(ModelError::Weights(format!(
                "{}: unexpected tensors {extra:?}",
                path.display()
            )));
        }
        Ok(dropped)
    }
}

/// The closed-form ResNet-18 of tests/interop/make_model_fixtures.py's `backbone_value`: the
/// committed camera fixtures leave the backbone out of their weight files (45 MB) and the tests
/// regenerate it. `k` is the tensor's position among the sorted `model.backbone.*` names.
pub fn fixture_backbone_value(name: &str, shape: &[usize], k: usize) -> Vec<f32> {
    let n: usize = shape.iter().product();
    (0..n)
        .map(|i| {
            let s = (0.7 * i as f64 + 1.3 * k as f64).sin();
            let v = if name.ends_with("running_var") {
                1.0 + 0.25 * (s + 1.0)
            } else if name.ends_with("running_mean") || name.ends_with("bias") {
                0.1 * s
            } else if shape.len() == 1 {
                1.0 + 0.1 * s
            } else {
                (3.0 / shape[1..].iter().product::<usize>() as f64).sqrt() * s
            };
            v as f32
        })
        .collect()
}
