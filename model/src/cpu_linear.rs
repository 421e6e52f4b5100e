//! Linear layers for inference on the CPU, where only a few rows pass through them.
//!
//! Why: at inference the encoder sees a handful of tokens (3 state-only, 14 at 96x128), so
//! every linear layer is a `[few, K] x [K, N]` product whose cost is reading the weights once.
//! A general gemm packs the whole weight matrix into its panel layout first, which reads and
//! writes it again: for the encoder's 13 MB of feed-forward weights per layer that packing is
//! most of the time. Here a few rows stream through the weights row by row instead (each weight
//! read once, in an order packed for it, column blocks across rayon's threads); above
//! [`STREAM_MAX_ROWS`] rows a gemm does the work ([`crate::linear::linear`]).

use burn::nn::Linear;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::ModelError;

/// Up to this many rows, stream through the weights; above, a gemm.
pub const STREAM_MAX_ROWS: usize = 16;

/// Output columns one rayon task computes (a multiple of TILE_COLS).
const COLUMN_BLOCK: usize = 8 * TILE_COLS;

/// A burn `Linear` (`y = x W + b`, `W` stored `[d_in, d_out]`) with its weights packed for
/// streaming: column panels of `TILE_COLS`, each `d_in x TILE_COLS` contiguous (the last padded
/// with zeros), so a tile's sums read one sequential run of memory.
#[derive(Debug, Clone)]
pub struct CpuLinear {
    d_in: usize,
    d_out: usize,
    panels: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl CpuLinear {
    pub fn new(linear: &Linear) -> Result<Self, ModelError> {
        let [d_in, d_out] = linear.weight.dims();
        let read = |d: TensorData, what: &str| {
            d.convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| ModelError::Weights(format!("CPU linear: reading the {what}: {e:?}")))
        };
        let w = read(linear.weight.val().into_data(), "weight")?;
        let n_panels = d_out.div_ceil(TILE_COLS);
        let mut panels = vec![0f32; n_panels * d_in * TILE_COLS];
        for (p, panel) in panels.chunks_exact_mut(d_in * TILE_COLS).enumerate() {
            let (c0, c1) = (p * TILE_COLS, ((p + 1) * TILE_COLS).min(d_out));
            for (kk, dst) in panel.chunks_exact_mut(TILE_COLS).enumerate() {
                dst[..c1 - c0].copy_from_slice(&w[kk * d_out + c0..kk * d_out + c1]);
            }
        }
        Ok(Self {
            d_in,
            d_out,
            panels,
            bias: linear
                .bias
                .as_ref()
                .map(|b| read(b.val().into_data(), "bias"))
                .transpose()?,
        })
    }

    /// `x [B, S, d_in]` to `[B, S, d_out]`; the same function as `linear.forward(x)`, which it
    /// falls back to should `x` not be plain f32 data.
    pub fn forward(&self, linear: &Linear, x: Tensor<3>) -> Tensor<3> {
        if !self.streams(&x) {
            return crate::linear::linear(linear, x);
        }
        let [b, s, _] = x.dims();
        let Ok(data) = x.clone().into_data().convert::<f32>().try_into_vec::<f32>() else {
            return crate::linear::linear(linear, x);
        };
        let out = self.stream(&data, b * s);
        Tensor::from_data(TensorData::new(out, [b, s, self.d_out]), &x.device())
    }

    /// Whether `x` streams (at most [`STREAM_MAX_ROWS`] rows of `d_in`); else a gemm
    /// ([`crate::linear::linear`]) does the work.
    pub fn streams(&self, x: &Tensor<3>) -> bool {
        let [b, s, d] = x.dims();
        b * s <= STREAM_MAX_ROWS && d == self.d_in
    }

    /// A few rows through the weights: each weight read once, the sums for a
    /// `TILE_ROWS x TILE_COLS` tile of the output held in registers over the whole of `d_in`.
    fn stream(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let (k, n) = (self.d_in, self.d_out);
        // Rows in groups of TILE_ROWS, the last one padded with zero rows.
        let groups = rows.div_ceil(TILE_ROWS);
        let mut xp = vec![0f32; groups * TILE_ROWS * k];
        xp[..rows * k].copy_from_slice(&x[..rows * k]);
        let tile = tile_fn();
        let blocks: Vec<(usize, Vec<f32>)> = (0..n.div_ceil(COLUMN_BLOCK))
            .into_par_iter()
            .map(|blk| {
                let (c0, c1) = (blk * COLUMN_BLOCK, ((blk + 1) * COLUMN_BLOCK).min(n));
                let width = c1 - c0;
                let mut acc = vec![0f32; rows * width];
                // Panel outer, row groups inner: a panel stays in L2 while every group reads it.
                for c in (c0..c1).step_by(TILE_COLS) {
                    let cols = (c1 - c).min(TILE_COLS);
                    let p = c / TILE_COLS;
                    let panel = &self.panels[p * k * TILE_COLS..(p + 1) * k * TILE_COLS];
                    for g in 0..groups {
                        let xg = &xp[g * TILE_ROWS * k..(g + 1) * TILE_ROWS * k];
                        // SAFETY: tile_fn picked a kernel this CPU supports.
                        let t = unsafe { tile(xg, k, panel) };
                        let valid = (rows - g * TILE_ROWS).min(TILE_ROWS);
                        for (r, tr) in t.iter().enumerate().take(valid) {
                            let at = (g * TILE_ROWS + r) * width + (c - c0);
                            acc[at..at + cols].copy_from_slice(&tr[..cols]);
                        }
                    }
                }
                (c0, acc)
            })
            .collect();
        let mut out = vec![0f32; rows * n];
        for (c0, acc) in blocks {
            let width = acc.len() / rows.max(1);
            for (r, a) in acc.chunks_exact(width.max(1)).enumerate() {
                out[r * n + c0..r * n + c0 + width].copy_from_slice(a);
            }
        }
        if let Some(bias) = &self.bias {
            for row in out.chunks_exact_mut(n) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        }
        out
    }
}

/// Rows and columns of one output tile of the streaming kernel: 4 x 32 floats, 8 AVX-512
/// registers of sums.
const TILE_ROWS: usize = 4;
const TILE_COLS: usize = 32;
type Tile = [[f32; TILE_COLS]; TILE_ROWS];
type TileFn = unsafe fn(&[f32], usize, &[f32]) -> Tile;

/// `x (TILE_ROWS x k) * panel (k x TILE_COLS)`. Inlined into each target-feature wrapper
/// below so that one body compiles to each instruction set.
#[inline(always)]
fn tile_body(x: &[f32], k: usize, panel: &[f32]) -> Tile {
    let mut acc = [[0f32; TILE_COLS]; TILE_ROWS];
    let xr: [&[f32]; TILE_ROWS] = std::array::from_fn(|r| &x[r * k..(r + 1) * k]);
    for (kk, wr) in panel.chunks_exact(TILE_COLS).enumerate().take(k) {
        for (a, xrow) in acc.iter_mut().zip(&xr) {
            let xv = xrow[kk];
            for (o, wv) in a.iter_mut().zip(wr) {
                *o += xv * wv;
            }
        }
    }
    acc
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512(x: &[f32], k: usize, panel: &[f32]) -> Tile {
    tile_body(x, k, panel)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn tile_avx2(x: &[f32], k: usize, panel: &[f32]) -> Tile {
    tile_body(x, k, panel)
}

unsafe fn tile_generic(x: &[f32], k: usize, panel: &[f32]) -> Tile {
    tile_body(x, k, panel)
}

/// The widest kernel this CPU runs.
fn tile_fn() -> TileFn {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return tile_avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return tile_avx2;
        }
    }
    tile_generic
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    /// The streamed path against burn's Linear, at widths that leave a partial panel and a
    /// partial column block, and a row count that leaves a partial row group; above
    /// STREAM_MAX_ROWS the call goes to burn.
    #[test]
    fn matches_burn_linear() {
        let device = Device::flex();
        for (rows, k, n) in [
            (1, 7, 5),
            (3, 512, 3200),
            (14, 64, 300),
            (17, 96, 260),
            (100, 33, 9),
        ] {
            let lin = LinearConfig::new(k, n).init(&device);
            let packed = CpuLinear::new(&lin).unwrap();
            let x = Tensor::<3>::random([1, rows, k], Distribution::Normal(0.0, 1.0), &device);
            let want = lin
                .forward(x.clone())
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let got = packed.forward(&lin, x);
            assert_eq!(got.dims(), [1, rows, n]);
            let got = got.into_data().try_to_vec::<f32>().unwrap();
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 1e-5, "{rows}x{k}x{n}: max abs err {err}");
        }
    }
}
