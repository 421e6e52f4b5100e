//! The vision path for inference on the CPU: ResNet-18 to layer4 and the 1x1 input projection,
//! on our own convolution instead of burn Flex's.
//!
//! Why: Flex's convolution converts every input to NHWC and every output back to NCHW, flattens
//! the weights on every call, and adds the bias, the residual and the ReLU as separate passes.
//! Here the activations stay NHWC from the first convolution to the tokens, the weights are
//! packed once (`[kh * kw * cin, cout]`, batch norm folded in), each convolution is an im2col
//! tile and one gemm-crate call per tile (the larger 3x3 stride-1 maps by Winograd's F(4x4, 3x3)
//! or F(2x2, 3x3) instead, [`super::winograd`]), and the bias, the residual and the ReLU are applied
//! to the tile while it is still in cache. Tiles run on rayon's pool (the one `--threads` sizes).
//!
//! The function is the same as the backbone's `ResNet18::forward` followed by
//! `encoder_img_feat_input_proj`, from the plain weights the network hands over
//! ([`TrunkWeights`]); only the order of the sums differs (a test beside the backbone holds it
//! to burn's convolutions, the parity tests to LeRobot's outputs).

use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use super::gemm::{Parallelism, gemm_packed};
use super::profile::{self, Group};
use super::streamed::{Panels, STREAM_MAX_ROWS};
use super::winograd::{self, winograd_tile};
use crate::ModelError;

/// An NHWC feature map: `n` images of `h x w` pixels with `c` channels, channels innermost.
#[derive(Debug, Clone)]
struct FeatureMap {
    n: usize,
    h: usize,
    w: usize,
    c: usize,
    data: Vec<f32>,
}

/// One convolution's weights as the network hands them to the trunk: `weight` in burn's and
/// PyTorch's layout `[cout, cin, k, k]` (square kernels, equal strides, symmetric padding: what
/// ResNet-18 has), with any batch norm after it already folded in.
#[derive(Debug, Clone)]
pub struct ConvWeights {
    pub cout: usize,
    pub cin: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
}

/// A basic block: `relu(conv2(relu(conv1(x))) + downsample?(x))`.
#[derive(Debug, Clone)]
pub struct BlockWeights {
    pub conv1: ConvWeights,
    pub conv2: ConvWeights,
    pub downsample: Option<ConvWeights>,
}

/// ResNet-18 to layer4 (the stem's convolution, then layer1's to layer4's blocks in order) and
/// the 1x1 projection to the transformer's width.
#[derive(Debug, Clone)]
pub struct TrunkWeights {
    pub conv1: ConvWeights,
    pub blocks: Vec<BlockWeights>,
    pub proj: ConvWeights,
}

/// A convolution with its batch norm folded in, weights packed for the gemm: row
/// `(ky * k + kx) * cin + ci`, column `co`, the order im2col lays out a patch.
#[derive(Debug, Clone)]
struct PackedConv {
    k: usize,
    stride: usize,
    pad: usize,
    cin: usize,
    cout: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
    /// For 3x3 stride-1 convolutions: the weights transformed for [`super::winograd`].
    winograd: Option<winograd::Weights>,
    /// The weights packed once in 16-column panels: streamed on maps of at most
    /// [`STREAM_MAX_ROWS`] pixels (layer4 at 96x128), where a gemm's packing of 9.4 MB of
    /// weights per convolution costs more than its products, and read as they are by our AVX2
    /// kernel for every im2col tile ([`gemm_packed`]): a gemm packed the whole weight matrix
    /// again for each tile (layer3 at 96x128: 2.4 MB for each of three 16-row tiles).
    panels: Panels,
}

/// About how many f32 one im2col tile holds (256 KiB: in L2 with the gemm's packed panels).
const TILE_FLOATS: usize = 64 * 1024;

impl PackedConv {
    /// Packs one convolution's weights.
    fn new(conv: &ConvWeights) -> Result<Self, ModelError> {
        let ConvWeights {
            cout,
            cin,
            k,
            stride,
            pad,
            ..
        } = *conv;
        if conv.weight.len() != cout * cin * k * k {
            return Err(ModelError::Weights(format!(
                "CPU trunk: {} convolution weights, expected {cout}x{cin}x{k}x{k}",
                conv.weight.len()
            )));
        }
        let w = &conv.weight;
        let mut weight = vec![0f32; k * k * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        weight[((ky * k + kx) * cin + ci) * cout + co] =
                            w[((co * cin + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
        let bias = match &conv.bias {
            Some(b) if b.len() == cout => b.clone(),
            Some(b) => {
                return Err(ModelError::Weights(format!(
                    "CPU trunk: {} convolution biases, expected {cout}",
                    b.len()
                )));
            }
            None => vec![0f32; cout],
        };
        let winograd = (k == 3 && stride == 1 && pad == 1 && winograd::supports(cin, cout))
            .then(|| winograd::Weights::new(w, cin, cout, winograd_tile(cout)));
        let panels = Panels::new(&weight, k * k * cin, cout);
        Ok(Self {
            k,
            stride,
            pad,
            cin,
            cout,
            weight,
            bias,
            winograd,
            panels,
        })
    }

    /// The direct convolution's FLOPs on `x` (as torch's FlopCounter counts them).
    fn flop(&self, x: &FeatureMap) -> u64 {
        let outputs = x.n * self.out_size(x.h) * self.out_size(x.w) * self.cout;
        2 * (outputs * self.cin * self.k * self.k) as u64
    }

    fn out_size(&self, size: usize) -> usize {
        (size + 2 * self.pad - self.k) / self.stride + 1
    }

    /// `relu?(conv(x) + bias + residual?)`; `residual` has the output's shape.
    fn forward(&self, x: &FeatureMap, residual: Option<&FeatureMap>, relu: bool) -> FeatureMap {
        let _span = profile::span(Group::Convolution, self.flop(x));
        match &self.winograd {
            Some(u) if winograd::takes(x.h, x.w) => self.forward_winograd(u, x, residual, relu),
            _ => self.forward_im2col(x, residual, relu),
        }
    }

    /// The 3x3 stride-1 convolution by Winograd (the tile size its weights were transformed
    /// for).
    fn forward_winograd(
        &self,
        u: &winograd::Weights,
        x: &FeatureMap,
        residual: Option<&FeatureMap>,
        relu: bool,
    ) -> FeatureMap {
        let conv = winograd::Conv {
            images: x.n,
            h: x.h,
            w: x.w,
            cin: self.cin,
            cout: self.cout,
            weights: u,
            bias: &self.bias,
            relu,
        };
        let mut out = vec![0f32; x.n * x.h * x.w * self.cout];
        conv.run(&x.data, residual.map(|r| &r.data[..]), &mut out);
        FeatureMap {
            n: x.n,
            h: x.h,
            w: x.w,
            c: self.cout,
            data: out,
        }
    }

    /// `max_pool_3x3_s2(relu(conv(x) + bias))` (conv1 and the max pool), the convolution
    /// computed in bands of pooled rows into a per-thread buffer that the pool reads while it is
    /// in cache: the convolution's output (19.6 MB at 480x640) is never written out whole. The
    /// bands overlap by one convolution row, computed twice.
    fn forward_max_pooled(&self, x: &FeatureMap) -> FeatureMap {
        let _span = profile::span(Group::Convolution, self.flop(x));
        let (oh, ow, n) = (self.out_size(x.h), self.out_size(x.w), self.cout);
        let (ph, pw) = (oh.div_ceil(2), ow.div_ceil(2));
        let kdim = self.k * self.k * self.cin;
        let tile = (TILE_FLOATS / kdim).clamp(16, 1024);
        // At least two bands per thread, so small maps (96x128: 24 pooled rows) keep both busy.
        let threads = rayon::current_num_threads().max(1);
        let band_rows = POOL_BAND_ROWS.min(ph.div_ceil(2 * threads)).max(1);
        let mut out = vec![0f32; x.n * ph * pw * n];
        for (img, dst) in out.chunks_exact_mut(ph * pw * n).enumerate() {
            dst.par_chunks_mut(band_rows * pw * n)
                .enumerate()
                .for_each_init(
                    || (Vec::new(), Vec::new()),
                    |(col, conv), (band, dst)| {
                        let p0 = band * band_rows;
                        let p1 = p0 + dst.len() / (pw * n);
                        // The convolution rows the band's pooling windows cover.
                        let (y0, y1) = ((2 * p0).saturating_sub(1), (2 * p1).min(oh));
                        let start = (img * oh + y0) * ow;
                        conv.resize((y1 - y0) * ow * n, 0.0);
                        for (t, c) in conv.chunks_mut(tile * n).enumerate() {
                            let m = c.len() / n;
                            col.resize(m * kdim, 0.0);
                            self.im2col(x, oh, ow, start + t * tile, m, col);
                            self.gemm_tile(col, c, Parallelism::None);
                            epilogue(c, &self.bias, None, true);
                        }
                        for (r, d) in dst.chunks_exact_mut(pw * n).enumerate() {
                            pool_row(conv, [y0, y1], ow, n, p0 + r, d);
                        }
                    },
                );
        }
        FeatureMap {
            n: x.n,
            h: ph,
            w: pw,
            c: n,
            data: out,
        }
    }

    /// `dst (m x cout) = lhs (m x kdim) · weight`, m from `dst`'s length.
    fn gemm_tile(&self, lhs: &[f32], dst: &mut [f32], par: Parallelism) {
        let (kdim, n) = (self.k * self.k * self.cin, self.cout);
        let m = dst.len() / n;
        assert_eq!(lhs.len(), m * kdim, "CPU trunk: im2col tile size");
        // SAFETY: dst is m x n row-major, lhs m x kdim row-major (asserted), weight kdim x n
        // row-major and its panels; without read_dst dst is only written.
        unsafe {
            gemm_packed(
                m,
                (dst.as_mut_ptr(), n),
                false,
                (lhs, 1, kdim),
                {
                    let (slivers, kn) = self.panels.slivers();
                    (&self.weight, slivers, kn)
                },
                par,
            );
        }
    }

    /// Any convolution as im2col tiles and one gemm per tile.
    fn forward_im2col(
        &self,
        x: &FeatureMap,
        residual: Option<&FeatureMap>,
        relu: bool,
    ) -> FeatureMap {
        let (oh, ow) = (self.out_size(x.h), self.out_size(x.w));
        let rows = x.n * oh * ow;
        let kdim = self.k * self.k * self.cin;
        let n = self.cout;
        // A 1x1 stride-1 convolution reads the NHWC map as it is: no im2col.
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        if rows <= STREAM_MAX_ROWS {
            let panels = &self.panels;
            let mut col = Vec::new();
            let lhs: &[f32] = if direct {
                &x.data
            } else {
                col.resize(rows * kdim, 0.0);
                self.im2col(x, oh, ow, 0, rows, &mut col);
                &col
            };
            let mut out = panels.stream(lhs, rows);
            epilogue(&mut out, &self.bias, residual.map(|r| &r.data[..]), relu);
            return FeatureMap {
                n: x.n,
                h: oh,
                w: ow,
                c: n,
                data: out,
            };
        }
        let mut out = vec![0f32; rows * n];
        let threads = rayon::current_num_threads().max(1);
        let tile = (TILE_FLOATS / kdim).clamp(16, 1024);
        // Enough tiles to keep every thread busy. Where a map is too small for that, or has
        // fewer pixels than output channels (the weights are then the larger operand, and each
        // tile would read all of them again: layer3 at 96x128, 48 pixels against 2.4 MB of
        // weights), one tile, its columns split across the threads.
        let tile = tile.min(rows.div_ceil(2 * threads)).max(16);
        let split_columns = rows <= tile || rows <= n;
        let run_tile = |(t, dst): (usize, &mut [f32]), col: &mut Vec<f32>| {
            let start = t * tile;
            let m = dst.len() / n;
            let lhs: &[f32] = if direct {
                &x.data[start * kdim..(start + m) * kdim]
            } else {
                col.resize(m * kdim, 0.0);
                self.im2col(x, oh, ow, start, m, col);
                col
            };
            let par = if split_columns {
                Parallelism::Rayon(threads)
            } else {
                Parallelism::None
            };
            self.gemm_tile(lhs, dst, par);
            let res = residual.map(|r| &r.data[start * n..(start + m) * n]);
            epilogue(dst, &self.bias, res, relu);
        };
        if split_columns {
            run_tile((0, &mut out), &mut Vec::new());
        } else {
            out.par_chunks_mut(tile * n)
                .enumerate()
                .for_each_init(Vec::new, |col, job| run_tile(job, col));
        }
        FeatureMap {
            n: x.n,
            h: oh,
            w: ow,
            c: n,
            data: out,
        }
    }

    /// Writes the patches of output rows `start..start + m` to `col` (`m x k*k*cin`), zeros
    /// where the kernel hangs over the padding. Each kernel row's in-bounds run of pixels is
    /// contiguous in NHWC, so it is one copy.
    fn im2col(
        &self,
        x: &FeatureMap,
        oh: usize,
        ow: usize,
        start: usize,
        m: usize,
        col: &mut [f32],
    ) {
        let (k, s, p, cin) = (self.k, self.stride, self.pad, self.cin);
        let kdim = k * k * cin;
        for r in 0..m {
            let idx = start + r;
            let (img, y, xo) = (idx / (oh * ow), (idx / ow) % oh, idx % ow);
            let patch = &mut col[r * kdim..(r + 1) * kdim];
            // Kernel columns whose input column lies inside the map.
            let x0 = (xo * s) as isize - p as isize;
            let kx_lo = (-x0).clamp(0, k as isize) as usize;
            let kx_hi = (x.w as isize - x0).clamp(0, k as isize) as usize;
            for ky in 0..k {
                let row = &mut patch[ky * k * cin..(ky + 1) * k * cin];
                let iy = (y * s + ky) as isize - p as isize;
                if iy < 0 || iy >= x.h as isize || kx_lo >= kx_hi {
                    row.fill(0.0);
                    continue;
                }
                row[..kx_lo * cin].fill(0.0);
                row[kx_hi * cin..].fill(0.0);
                let ix = (x0 + kx_lo as isize) as usize;
                let src = ((img * x.h + iy as usize) * x.w + ix) * cin;
                row[kx_lo * cin..kx_hi * cin]
                    .copy_from_slice(&x.data[src..src + (kx_hi - kx_lo) * cin]);
            }
        }
    }
}

/// Bias, residual and ReLU over one output tile (`rows x bias.len()`), in one pass.
fn epilogue(dst: &mut [f32], bias: &[f32], residual: Option<&[f32]>, relu: bool) {
    let n = bias.len();
    match residual {
        Some(res) => {
            for (d, r) in dst.chunks_exact_mut(n).zip(res.chunks_exact(n)) {
                for ((v, b), r) in d.iter_mut().zip(bias).zip(r) {
                    *v += b + r;
                }
            }
        }
        None => {
            for d in dst.chunks_exact_mut(n) {
                for (v, b) in d.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        }
    }
    if relu {
        for v in dst.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

/// The most pooled rows per band of [`PackedConv::forward_max_pooled`]: 8 (17 convolution
/// rows, 1.4 MB at 480x640, in a core's L2).
const POOL_BAND_ROWS: usize = 8;

/// One output row `py` of the 3x3 stride-2 max pool (padding 1, as torch's: padded cells never
/// win) from convolution rows `rows[0]..rows[1]` of a `w`-wide, `c`-channel map held in `src`.
fn pool_row(src: &[f32], rows: [usize; 2], w: usize, c: usize, py: usize, dst: &mut [f32]) {
    dst.fill(f32::NEG_INFINITY);
    for ky in 0..3 {
        let iy = (2 * py + ky) as isize - 1;
        if iy < rows[0] as isize || iy >= rows[1] as isize {
            continue;
        }
        let src_row = (iy as usize - rows[0]) * w;
        for (xo, d) in dst.chunks_exact_mut(c).enumerate() {
            for kx in 0..3 {
                let ix = (2 * xo + kx) as isize - 1;
                if ix < 0 || ix >= w as isize {
                    continue;
                }
                let s = &src[(src_row + ix as usize) * c..][..c];
                for (a, b) in d.iter_mut().zip(s) {
                    *a = a.max(*b);
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
struct PackedBlock {
    conv1: PackedConv,
    conv2: PackedConv,
    downsample: Option<PackedConv>,
}

impl PackedBlock {
    fn new(b: &BlockWeights) -> Result<Self, ModelError> {
        Ok(Self {
            conv1: PackedConv::new(&b.conv1)?,
            conv2: PackedConv::new(&b.conv2)?,
            downsample: b.downsample.as_ref().map(PackedConv::new).transpose()?,
        })
    }

    fn forward(&self, x: FeatureMap) -> FeatureMap {
        let identity = self.downsample.as_ref().map(|d| d.forward(&x, None, false));
        let out = self.conv1.forward(&x, None, true);
        self.conv2
            .forward(&out, Some(identity.as_ref().unwrap_or(&x)), true)
    }
}

/// ResNet-18 to layer4 plus the image-feature projection, packed for the CPU.
#[derive(Debug, Clone)]
pub struct CpuVisionTrunk {
    conv1: PackedConv,
    blocks: Vec<PackedBlock>,
    proj: PackedConv,
}

impl CpuVisionTrunk {
    /// Packs the trunk's weights (`ResNet18::trunk_weights` hands them over).
    pub fn new(weights: &TrunkWeights) -> Result<Self, ModelError> {
        Ok(Self {
            conv1: PackedConv::new(&weights.conv1)?,
            blocks: weights
                .blocks
                .iter()
                .map(PackedBlock::new)
                .collect::<Result<_, _>>()?,
            proj: PackedConv::new(&weights.proj)?,
        })
    }

    /// `[B, 3, H, W]` (ImageNet-normalized) to the camera's tokens `[B, h*w, dim_model]`, in
    /// the order of `reshape([B, D, h*w]).swap_dims(1, 2)` on the NCHW map (row-major pixels).
    /// Also returns layer4's `(h, w)`.
    pub fn forward(
        &self,
        image: Tensor<4>,
        device: &Device,
    ) -> Result<(Tensor<3>, [usize; 2]), ModelError> {
        let [n, c, h, w] = image.dims();
        if c != self.conv1.cin {
            return Err(ModelError::Input(format!(
                "image has {c} channels, the backbone expects {}",
                self.conv1.cin
            )));
        }
        let data = to_vec(image.permute([0, 2, 3, 1]).into_data(), "image")?;
        let x = FeatureMap { n, h, w, c, data };
        let mut x = self.conv1.forward_max_pooled(&x);
        for b in &self.blocks {
            x = b.forward(x);
        }
        let tokens = self.proj.forward(&x, None, false);
        let (fh, fw) = (tokens.h, tokens.w);
        let t = Tensor::from_data(TensorData::new(tokens.data, [n, fh * fw, tokens.c]), device);
        Ok((t, [fh, fw]))
    }
}

fn to_vec(data: TensorData, what: &str) -> Result<Vec<f32>, ModelError> {
    data.convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| ModelError::Input(format!("CPU trunk: reading the {what}: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Winograd, both tile sizes, against im2col on one convolution: odd sizes (partial
    /// tiles), two images, residual and ReLU.
    #[test]
    fn winograd_matches_im2col() {
        // Fixed weights in the range of the default init (±1/sqrt(fan-in)): drawn from the
        // process-wide generator, the other tests' draws changed them from run to run, and with
        // them the rounding this tolerance is set against.
        let weight: Vec<f32> = (0..48 * 32 * 9)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) / (32.0 * 9.0f32).sqrt())
            .collect();
        let bias: Vec<f32> = (0..48).map(|i| (i % 7) as f32 * 0.02 - 0.06).collect();
        let packed = PackedConv::new(&ConvWeights {
            cout: 48,
            cin: 32,
            k: 3,
            stride: 1,
            pad: 1,
            weight: weight.clone(),
            bias: Some(bias),
        })
        .unwrap();
        // 17x23: one block of tiles; 61x77: several blocks (for both tile sizes), in parallel.
        for (n, h, w) in [(2, 17, 23), (1, 61, 77)] {
            let map = |c: usize, seed: f32| FeatureMap {
                n,
                h,
                w,
                c,
                data: (0..n * h * w * c)
                    .map(|i| (i as f32 * 0.37 + seed).sin())
                    .collect(),
            };
            let (x, res) = (map(32, 0.1), map(48, 0.7));
            for tile in [winograd::Tile::F2, winograd::Tile::F4] {
                let u = winograd::Weights::new(&weight, 32, 48, tile);
                for relu in [false, true] {
                    let a = packed.forward_winograd(&u, &x, Some(&res), relu);
                    let b = packed.forward_im2col(&x, Some(&res), relu);
                    let err = a
                        .data
                        .iter()
                        .zip(&b.data)
                        .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                    assert!(
                        err <= 1e-5,
                        "{h}x{w} {tile:?}, relu {relu}: max abs err {err}"
                    );
                }
            }
        }
    }
}
