//! AdamW as torch implements it, with LeRobot's two parameter groups, and clipping by the global
//! gradient norm as torch's `clip_grad_norm_` does.
//!
//! burn's own optimizer would do for the update, but its `GradientClipping::Norm` clips each tensor
//! on its own, its epsilon defaults to 1e-5, and its state is keyed by `ParamId`s, which change
//! when a model is reloaded from `model.safetensors`. Here the state is keyed by the parameter's
//! module path (`backbone.layer1.0.conv1.weight`), so a resumed run picks up exactly where it was.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use act_model::weights::{Named, read_safetensors_f32, write_safetensors_f32};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::TrainError;

/// LeRobot's backbone group: parameters under `model.backbone` (here the `backbone` field of
/// [`act_model::Act`]) train at `lr_backbone`.
pub const BACKBONE_PREFIX: &str = "backbone.";

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
}

/// The learning rates of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupLr {
    pub lr: f64,
    pub lr_backbone: f64,
}

impl GroupLr {
    fn of(&self, path: &str) -> f64 {
        if path.starts_with(BACKBONE_PREFIX) {
            self.lr_backbone
        } else {
            self.lr
        }
    }
}

struct Moments {
    exp_avg: Tensor<1>,
    exp_avg_sq: Tensor<1>,
}

pub struct AdamW {
    pub config: AdamWConfig,
    /// Steps taken (torch's per-parameter `step`, the same for all here).
    pub step: u64,
    state: HashMap<String, Moments>,
    /// See `Step::fused`.
    fused: bool,
}

/// The global L2 norm of all gradients (torch's `total_norm` with norm_type 2); an error when the
/// device fails to compute it (on a GPU: out of memory, a lost device).
pub fn global_grad_norm<M: Module>(
    module: &M,
    grads: &mut GradientsParams,
) -> Result<f64, crate::TrainError> {
    struct Norm<'a> {
        grads: &'a mut GradientsParams,
        parts: Vec<Tensor<1>>,
        /// Sum of squares of the gradients read in place on the CPU.
        sum_sq: f64,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let Some(g) = self.grads.remove::<D>(param.id) else {
                return;
            };
            let g = if on_cpu_f32(&g) {
                let mut data = g.into_data();
                self.sum_sq += sum_sq(as_f32(&mut data));
                Tensor::from_data(data, &Device::flex())
            } else {
                self.parts.push(g.clone().square().sum());
                g
            };
            self.grads.register(param.id, g);
        }
    }
    let mut n = Norm {
        grads,
        parts: Vec::new(),
        sum_sq: 0.0,
    };
    module.visit(&mut n);
    let mut sq = n.sum_sq;
    if !n.parts.is_empty() {
        sq += Tensor::cat(n.parts, 0)
            .sum()
            .try_into_scalar::<f32>()
            .map_err(|e| crate::TrainError::Device(format!("reading the gradient norm: {e:?}")))?
            as f64;
    }
    Ok(sq.sqrt())
}

/// Whether the tensor's values can be worked on in place as f32 on the CPU (`into_data` does not
/// copy when the tensor holds its buffer alone, as gradients, moments and freshly unwrapped
/// parameters do, and `from_data` takes the buffer back).
fn on_cpu_f32<const D: usize>(t: &Tensor<D>) -> bool {
    t.device() == Device::flex() && t.dtype() == DType::F32
}

fn as_f32(data: &mut TensorData) -> &mut [f32] {
    // on_cpu_f32 checked the dtype.
    data.as_mut_slice::<f32>()
        .expect("an f32 tensor's data is f32")
}

/// Elements per parallel task in the fused passes.
const CHUNK: usize = 1 << 15;

/// Sum of squares in f64, the chunks' partial sums added in order (rayon's own reduction splits
/// adaptively, and a norm that changed in its last bits between runs could change a clipped
/// step: exact resume needs the same bits).
fn sum_sq(v: &[f32]) -> f64 {
    let parts: Vec<f64> = v
        .par_chunks(CHUNK)
        .map(|c| c.iter().map(|&x| x as f64 * x as f64).sum::<f64>())
        .collect();
    parts.iter().sum()
}

/// torch's `clip_grad_norm_` factor: `min(1, max_norm / (total_norm + 1e-6))`; 1 when disabled.
pub fn clip_coefficient(total_norm: f64, max_norm: f64) -> f64 {
    if max_norm <= 0.0 {
        return 1.0;
    }
    (max_norm / (total_norm + 1e-6)).min(1.0)
}

struct Step<'a> {
    path: Vec<String>,
    grads: &'a mut GradientsParams,
    state: &'a mut HashMap<String, Moments>,
    config: AdamWConfig,
    lr: GroupLr,
    /// Gradient scale from clipping.
    scale: f64,
    step: u64,
    /// The single-pass update on CPU tensors; off for the test that holds it to the tensor ops.
    fused: bool,
}

/// One parameter's update factors, in f32 as the tensor ops apply them.
#[derive(Clone, Copy)]
struct Factors {
    scale: f32,
    decay: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    bc2_sqrt: f32,
    eps: f32,
    step_size: f32,
}

impl Factors {
    /// torch.optim.AdamW's single-tensor path for one element, in its order of operations
    /// (the same as `update_tensors`, so both give the same bits).
    #[inline(always)]
    fn update(&self, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
        let g = g * self.scale;
        let decayed = *p * self.decay;
        *m += (g - *m) * self.one_minus_b1;
        *v = *v * self.b2 + g * g * self.one_minus_b2;
        let denom = v.sqrt() / self.bc2_sqrt + self.eps;
        *p = decayed - *m / denom * self.step_size;
    }
}

impl ModuleMapper for Step<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let path = self.path.join(".");
        let shape = tensor.dims();
        let n: usize = shape.iter().product();
        let require_grad = tensor.is_require_grad();
        let p = tensor.inner().reshape([n]);
        let g = grad.reshape([n]);
        let [b1, b2] = self.config.betas;
        let lr = self.lr.of(&path);
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let f = Factors {
            scale: self.scale as f32,
            decay: (1.0 - lr * self.config.weight_decay) as f32,
            one_minus_b1: (1.0 - b1) as f32,
            b2: b2 as f32,
            one_minus_b2: (1.0 - b2) as f32,
            bc2_sqrt: bc2.sqrt() as f32,
            eps: self.config.eps as f32,
            step_size: (lr / bc1) as f32,
        };
        let m = self.state.remove(&path);
        let cpu = on_cpu_f32(&p)
            && on_cpu_f32(&g)
            && m.as_ref()
                .is_none_or(|m| on_cpu_f32(&m.exp_avg) && on_cpu_f32(&m.exp_avg_sq));
        let (p, moments) = if self.fused && cpu {
            update_fused(p, g, m, f)
        } else {
            update_tensors(p, g, m, f)
        };
        self.state.insert(path, moments);
        let mut out = Tensor::from_inner(p.reshape(shape));
        if require_grad {
            out = out.require_grad();
        }
        Param::from_mapped_value(id, out, mapper)
    }
}

/// The update as burn tensor ops (any device).
fn update_tensors(
    p: Tensor<1>,
    g: Tensor<1>,
    m: Option<Moments>,
    f: Factors,
) -> (Tensor<1>, Moments) {
    let g = g * f.scale;
    let (exp_avg, exp_avg_sq) = match m {
        Some(m) => (m.exp_avg, m.exp_avg_sq),
        None => (g.zeros_like(), g.zeros_like()),
    };
    let p = p * f.decay;
    let exp_avg = exp_avg.clone() + (g.clone() - exp_avg) * f.one_minus_b1;
    let exp_avg_sq = exp_avg_sq * f.b2 + g.clone() * g * f.one_minus_b2;
    let denom = exp_avg_sq.clone().sqrt() / f.bc2_sqrt + f.eps;
    let p = p - exp_avg.clone() / denom * f.step_size;
    (
        p,
        Moments {
            exp_avg,
            exp_avg_sq,
        },
    )
}

/// The update in one parallel pass over the CPU buffers, in place (all f32 on the CPU).
fn update_fused(
    p: Tensor<1>,
    g: Tensor<1>,
    m: Option<Moments>,
    f: Factors,
) -> (Tensor<1>, Moments) {
    let n = p.dims()[0];
    let data = |t: Tensor<1>| t.into_data();
    let (mut pd, mut gd) = (data(p), data(g));
    let (mut md, mut vd) = match m {
        Some(m) => (data(m.exp_avg), data(m.exp_avg_sq)),
        None => {
            let zeros = || TensorData::new(vec![0f32; n], [n]);
            (zeros(), zeros())
        }
    };
    let gs: &[f32] = as_f32(&mut gd);
    as_f32(&mut pd)
        .par_chunks_mut(CHUNK)
        .zip(gs.par_chunks(CHUNK))
        .zip(as_f32(&mut md).par_chunks_mut(CHUNK))
        .zip(as_f32(&mut vd).par_chunks_mut(CHUNK))
        .for_each(|(((p, g), m), v)| {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
                f.update(p, g, m, v);
            }
        });
    let device = Device::flex();
    let t = |d: TensorData| Tensor::<1>::from_data(d, &device);
    (
        t(pd),
        Moments {
            exp_avg: t(md),
            exp_avg_sq: t(vd),
        },
    )
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> Self {
        Self {
            config,
            step: 0,
            state: HashMap::new(),
            fused: true,
        }
    }

    /// One update of every parameter that has a gradient, the gradients first scaled by `scale`
    /// (the clip coefficient).
    pub fn step<M: Module>(
        &mut self,
        lr: GroupLr,
        module: M,
        mut grads: GradientsParams,
        scale: f64,
    ) -> M {
        self.step += 1;
        module.map(&mut Step {
            path: Vec::new(),
            grads: &mut grads,
            state: &mut self.state,
            config: self.config,
            lr,
            scale,
            step: self.step,
            fused: self.fused,
        })
    }

    /// The moments under `<path>.exp_avg` / `<path>.exp_avg_sq`, and the step count.
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let mut named = Named::new();
        for (k, m) in &self.state {
            for (suffix, t) in [("exp_avg", &m.exp_avg), ("exp_avg_sq", &m.exp_avg_sq)] {
                let v = t
                    .clone()
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| TrainError::State(format!("{k}: {e:?}")))?;
                named.insert(format!("{k}.{suffix}"), (vec![v.len()], v));
            }
        }
        let meta = std::collections::HashMap::from([("step".to_string(), self.step.to_string())]);
        write_safetensors_f32(path, &named, Some(meta))?;
        Ok(())
    }

    /// Restores the state saved by [`AdamW::save`]; every trainable parameter of `module` that has
    /// state there must match its size.
    pub fn load<M: Module>(
        &mut self,
        path: &Path,
        step: u64,
        module: &M,
        device: &Device,
    ) -> Result<(), TrainError> {
        let mut named = read_safetensors_f32(path)?;
        let numel = parameter_sizes(module);
        let inner = device.clone().inner();
        let mut state = HashMap::new();
        for (p, n) in numel {
            let (Some((_, a)), Some((_, b))) = (
                named.remove(&format!("{p}.exp_avg")),
                named.remove(&format!("{p}.exp_avg_sq")),
            ) else {
                if step == 0 {
                    continue;
                }
                return Err(TrainError::State(format!(
                    "{}: no moments for parameter `{p}`",
                    path.display()
                )));
            };
            if a.len() != n || b.len() != n {
                return Err(TrainError::State(format!(
                    "{}: `{p}` has {} values, the parameter {n}",
                    path.display(),
                    a.len()
                )));
            }
            let t = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [n]), &inner);
            state.insert(
                p,
                Moments {
                    exp_avg: t(a),
                    exp_avg_sq: t(b),
                },
            );
        }
        if let Some(k) = named.keys().next() {
            return Err(TrainError::State(format!(
                "{}: `{k}` belongs to no parameter of this model",
                path.display()
            )));
        }
        self.state = state;
        self.step = step;
        Ok(())
    }
}

/// Every trainable parameter's path and element count.
pub fn parameter_sizes<M: Module>(module: &M) -> BTreeMap<String, usize> {
    struct V {
        path: Vec<String>,
        out: BTreeMap<String, usize>,
    }
    impl ModuleVisitor for V {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.is_require_grad() {
                self.out
                    .insert(self.path.join("."), param.shape().num_elements());
            }
        }
    }
    let mut v = V {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut v);
    v.out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;

    #[derive(Module, Debug)]
    struct Lin {
        weight: Param<Tensor<2>>,
    }

    #[derive(Module, Debug)]
    struct Vec1 {
        weight: Param<Tensor<1>>,
    }

    #[derive(Module, Debug)]
    struct Toy {
        backbone: Lin,
        head: Vec1,
    }

    fn fixture() -> Named {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/adamw.safetensors");
        read_safetensors_f32(&p).unwrap()
    }

    fn t<const D: usize>(f: &Named, k: &str, device: &Device) -> Tensor<D> {
        let (s, v) = &f[k];
        Tensor::from_data(TensorData::new(v.clone(), s.clone()), device)
    }

    /// torch.optim.AdamW (as LeRobot's ACT preset builds it) with clip_grad_norm_, recorded by
    /// tests/interop/make_optim_fixture.py: same parameters after each of 6 steps.
    #[test]
    fn matches_lerobots_adamw_and_global_clip() {
        let f = fixture();
        let device = Device::flex().autodiff();
        let hyper = &f["hyper"].1;
        let (lr, lr_b, wd, clip) = (
            hyper[0] as f64,
            hyper[1] as f64,
            hyper[2] as f64,
            hyper[3] as f64,
        );
        let mut toy = Toy {
            backbone: Lin {
                weight: Param::from_tensor(t(&f, "p0.backbone.weight", &device)),
            },
            head: Vec1 {
                weight: Param::from_tensor(t(&f, "p0.head.weight", &device)),
            },
        };
        let sizes = parameter_sizes(&toy);
        assert_eq!(
            sizes.keys().collect::<Vec<_>>(),
            ["backbone.weight", "head.weight"]
        );
        let mut opt = AdamW::new(AdamWConfig {
            betas: [0.9, 0.999],
            eps: 1e-8,
            weight_decay: wd,
        });
        let inner = device.clone().inner();
        for step in 0..6 {
            let mut grads = GradientsParams::new();
            grads.register(
                toy.backbone.weight.id,
                t::<2>(&f, &format!("grad.{step}.backbone.weight"), &inner),
            );
            grads.register(
                toy.head.weight.id,
                t::<1>(&f, &format!("grad.{step}.head.weight"), &inner),
            );
            let norm = global_grad_norm(&toy, &mut grads).unwrap();
            let want_norm = f["norm"].1[step] as f64;
            assert!(
                (norm - want_norm).abs() < 1e-5 * want_norm,
                "{norm} vs {want_norm}"
            );
            toy = opt.step(
                GroupLr {
                    lr,
                    lr_backbone: lr_b,
                },
                toy,
                grads,
                clip_coefficient(norm, clip),
            );
            for (k, got) in [
                ("backbone.weight", toy.backbone.weight.val().into_data()),
                ("head.weight", toy.head.weight.val().into_data()),
            ] {
                let got = got.convert::<f32>().try_into_vec::<f32>().unwrap();
                let want = &f[&format!("p.{step}.{k}")].1;
                for (g, w) in got.iter().zip(want) {
                    assert!((g - w).abs() < 2e-6, "step {step} {k}: {g} vs {w}");
                }
            }
        }
        // The state survives a save and load under the parameter paths.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("opt.safetensors");
        opt.save(&p).unwrap();
        let mut again = AdamW::new(opt.config);
        again.load(&p, opt.step, &toy, &device).unwrap();
        assert_eq!(again.step, 6);
        assert_eq!(again.state.len(), 2);
    }

    /// The single-pass CPU update gives the tensor ops' bits, moments included, over steps that
    /// start from zero moments, with clipping and both learning rates.
    #[test]
    fn fused_update_is_the_tensor_update_bit_for_bit() {
        let device = Device::flex().autodiff();
        let inner = device.clone().inner();
        let vals = |n: usize, k: f32| -> Vec<f32> {
            (0..n)
                .map(|i| ((i as f32 * 0.37 + k).sin()) * 0.1)
                .collect()
        };
        let toy = || Toy {
            backbone: Lin {
                weight: Param::from_tensor(Tensor::from_data(
                    TensorData::new(vals(70_000, 0.0), [700, 100]),
                    &device,
                )),
            },
            head: Vec1 {
                weight: Param::from_tensor(Tensor::from_data(
                    TensorData::new(vals(33, 1.0), [33]),
                    &device,
                )),
            },
        };
        let config = AdamWConfig {
            betas: [0.9, 0.999],
            eps: 1e-8,
            weight_decay: 1e-4,
        };
        let mut runs = Vec::new();
        for fused in [true, false] {
            let mut m = toy();
            let mut opt = AdamW::new(config);
            opt.fused = fused;
            for step in 0..3 {
                let mut grads = GradientsParams::new();
                let g = |n: usize| {
                    Tensor::<1>::from_data(TensorData::new(vals(n, step as f32 + 2.0), [n]), &inner)
                };
                grads.register(m.backbone.weight.id, g(70_000).reshape([700, 100]));
                grads.register(m.head.weight.id, g(33));
                let norm = global_grad_norm(&m, &mut grads).unwrap();
                let lr = GroupLr {
                    lr: 1e-3,
                    lr_backbone: 1e-4,
                };
                m = opt.step(lr, m, grads, clip_coefficient(norm, 1.0));
            }
            let bits = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap();
            let mut out = vec![
                bits(m.backbone.weight.val().reshape([70_000])),
                bits(m.head.weight.val()),
            ];
            for k in ["backbone.weight", "head.weight"] {
                out.push(bits(opt.state[k].exp_avg.clone()));
                out.push(bits(opt.state[k].exp_avg_sq.clone()));
            }
            runs.push(out);
        }
        assert_eq!(runs[0], runs[1]);
    }

    #[test]
    fn clip_coefficient_is_torchs() {
        assert_eq!(clip_coefficient(0.5, 1.0), 1.0);
        assert!((clip_coefficient(20.0, 10.0) - 10.0 / (20.0 + 1e-6)).abs() < 1e-15);
        assert_eq!(clip_coefficient(1e9, 0.0), 1.0);
    }
}
