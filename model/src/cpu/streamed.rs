//! Linear layers for inference on the CPU, where only a few rows pass through them.
//!
//! Why: at inference the encoder sees a handful of tokens (3 state-only, 14 at 96x128), so
//! every linear layer is a `[few, K] x [K, N]` product whose cost is reading the weights once.
//! A general gemm packs the whole weight matrix into its panel layout first, which reads and
//! writes it again: for the encoder's 13 MB of feed-forward weights per layer that packing is
//! most of the time. Here a few rows stream through the weights row by row instead (each weight
//! read once, in an order packed for it, column blocks across rayon's threads); above
//! [`STREAM_MAX_ROWS`] rows a gemm does the work ([`super::linear::linear`]).

use burn::nn::Linear;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::isa::{Isa, isa};
use super::profile;
use crate::ModelError;

/// Up to this many rows, stream through the weights; above, a gemm.
pub const STREAM_MAX_ROWS: usize = 16;

/// Output columns one rayon task computes (a multiple of TILE_COLS): 8 tasks for the 512
/// columns of an attention projection, so a core slowed by another process hands work over.
const COLUMN_BLOCK: usize = 4 * TILE_COLS;

/// A `[d_in, d_out]` weight matrix packed for streaming: column panels of `TILE_COLS`, each
/// `d_in x TILE_COLS` contiguous (the last padded with zeros), so a tile's sums read one
/// sequential run of memory. Also the CPU trunk's layer4 convolutions, whose maps are a few
/// pixels at 96x128.
#[derive(Debug, Clone)]
pub(crate) struct Panels {
    d_in: usize,
    d_out: usize,
    panels: Vec<f32>,
}

impl Panels {
    /// `w`: `[d_in, d_out]` row-major.
    pub(crate) fn new(w: &[f32], d_in: usize, d_out: usize) -> Self {
        let n_panels = d_out.div_ceil(TILE_COLS);
        let mut panels = vec![0f32; n_panels * d_in * TILE_COLS];
        for (p, panel) in panels.chunks_exact_mut(d_in * TILE_COLS).enumerate() {
            let (c0, c1) = (p * TILE_COLS, ((p + 1) * TILE_COLS).min(d_out));
            for (kk, dst) in panel.chunks_exact_mut(TILE_COLS).enumerate() {
                dst[..c1 - c0].copy_from_slice(&w[kk * d_out + c0..kk * d_out + c1]);
            }
        }
        Self {
            d_in,
            d_out,
            panels,
        }
    }

    /// A few rows (up to [`STREAM_MAX_ROWS`]) through the weights in one pass: each weight read
    /// once, the sums for every row and `TILE_COLS` columns held in registers over the whole of
    /// `d_in`. (Groups of 4 rows, each reading a panel again, left the memory idle while the
    /// later groups ran: 14 rows took twice as long as 3. Streaming the decoder's 100 queries
    /// in groups of 16 was slower than the gemm: 6.1-7.9 ms against 5.3-6.7 for the decoder.)
    pub(crate) fn stream(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let (k, n) = (self.d_in, self.d_out);
        assert!(
            rows <= STREAM_MAX_ROWS,
            "streamed linear: {rows} rows to stream"
        );
        // The rows transposed, `[k][rows]`: a step of the kernel reads one run of them.
        let mut xt = vec![0f32; k * rows];
        for (r, xr) in x.chunks_exact(k).take(rows).enumerate() {
            for (kk, v) in xr.iter().enumerate() {
                xt[kk * rows + r] = *v;
            }
        }
        let tile = tile_fn(rows);
        let blocks: Vec<(usize, Vec<f32>)> = (0..n.div_ceil(COLUMN_BLOCK))
            .into_par_iter()
            .map(|blk| {
                let (c0, c1) = (blk * COLUMN_BLOCK, ((blk + 1) * COLUMN_BLOCK).min(n));
                let width = c1 - c0;
                let mut acc = vec![0f32; rows * width];
                for c in (c0..c1).step_by(TILE_COLS) {
                    let cols = (c1 - c).min(TILE_COLS);
                    let p = c / TILE_COLS;
                    let panel = &self.panels[p * k * TILE_COLS..(p + 1) * k * TILE_COLS];
                    // SAFETY: tile_fn picked a kernel this CPU supports, for these rows.
                    let t = unsafe { tile(&xt, panel) };
                    for (r, tr) in t.iter().enumerate().take(rows) {
                        let at = r * width + (c - c0);
                        acc[at..at + cols].copy_from_slice(&tr[..cols]);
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
        out
    }
}

/// A burn `Linear` (`y = x W + b`, `W` stored `[d_in, d_out]`) with its weights packed for
/// streaming ([`Panels`]).
#[derive(Debug, Clone)]
pub struct CpuLinear {
    weight: Panels,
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
        Ok(Self {
            weight: Panels::new(&w, d_in, d_out),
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
            return super::linear::linear(linear, x);
        }
        let [b, s, _] = x.dims();
        let flop = 2 * (b * s * self.weight.d_in * self.weight.d_out) as u64;
        let _span = profile::span(profile::linear_group(), flop);
        let Ok(data) = x.clone().into_data().convert::<f32>().try_into_vec::<f32>() else {
            return super::linear::linear(linear, x);
        };
        let mut out = self.weight.stream(&data, b * s);
        if let Some(bias) = &self.bias {
            for row in out.chunks_exact_mut(self.weight.d_out) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        }
        Tensor::from_data(TensorData::new(out, [b, s, self.weight.d_out]), &x.device())
    }

    /// Whether `x` streams (at most [`STREAM_MAX_ROWS`] rows of `d_in`); else a gemm
    /// ([`super::linear::linear`]) does the work.
    pub fn streams(&self, x: &Tensor<3>) -> bool {
        let [b, s, d] = x.dims();
        b * s <= STREAM_MAX_ROWS && d == self.weight.d_in
    }
}

/// Columns of one output tile of the streaming kernel: one AVX-512 register per row.
const TILE_COLS: usize = 16;
/// A kernel's sums: its first `R` rows (up to [`STREAM_MAX_ROWS`], 16 registers of AVX-512's
/// 32).
type Tile = [[f32; TILE_COLS]; STREAM_MAX_ROWS];
type TileFn = unsafe fn(&[f32], &[f32]) -> Tile;

/// `x (R x k, given transposed: xt[kk * R + r]) * panel (k x TILE_COLS)` into the first `R`
/// rows, with fused multiply-adds where `FMA` (one rounding per step, as the AVX-512 kernel;
/// without, a product and a sum). Inlined into the AVX2 wrapper and the generic one.
#[inline(always)]
fn tile_body<const R: usize, const FMA: bool>(xt: &[f32], panel: &[f32]) -> Tile {
    let mut acc = [[0f32; TILE_COLS]; STREAM_MAX_ROWS];
    for (xk, wr) in xt.chunks_exact(R).zip(panel.chunks_exact(TILE_COLS)) {
        for (a, &xv) in acc.iter_mut().zip(xk) {
            for (o, &wv) in a.iter_mut().zip(wr) {
                *o = if FMA {
                    xv.mul_add(wv, *o)
                } else {
                    *o + xv * wv
                };
            }
        }
    }
    acc
}

/// How far ahead of its reads the AVX-512 kernel asks for the weights (2 KiB, 32 steps; past a
/// panel's end is the next panel, which the next call reads). One stream per core from memory
/// was 7-9 GB/s at 14 rows without it, 10-12 with it (a loop over 40 distinct 512 x 3200
/// layers, 262 MB).
const PREFETCH_FLOATS: usize = 512;

/// The AVX-512 kernel in intrinsics: written as arrays, the compiler kept more than a few rows
/// of sums in memory rather than in registers (ten times slower at 8 rows).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const R: usize>(xt: &[f32], panel: &[f32]) -> Tile {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); R];
    for (xk, wr) in xt.chunks_exact(R).zip(panel.chunks_exact(TILE_COLS)) {
        // SAFETY: wr holds TILE_COLS = 16 floats.
        let w = unsafe { _mm512_loadu_ps(wr.as_ptr()) };
        _mm_prefetch::<_MM_HINT_T0>(wr.as_ptr().wrapping_add(PREFETCH_FLOATS).cast());
        for (a, &xv) in acc.iter_mut().zip(xk) {
            *a = _mm512_fmadd_ps(_mm512_set1_ps(xv), w, *a);
        }
    }
    let mut out = [[0f32; TILE_COLS]; STREAM_MAX_ROWS];
    for (o, a) in out.iter_mut().zip(acc) {
        // SAFETY: o holds 16 floats.
        unsafe { _mm512_storeu_ps(o.as_mut_ptr(), a) };
    }
    out
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const R: usize>(xt: &[f32], panel: &[f32]) -> Tile {
    tile_body::<R, true>(xt, panel)
}

unsafe fn tile_generic<const R: usize>(xt: &[f32], panel: &[f32]) -> Tile {
    tile_body::<R, false>(xt, panel)
}

/// The widest kernel this CPU runs, for `rows` rows (1 to [`STREAM_MAX_ROWS`]).
fn tile_fn(rows: usize) -> TileFn {
    macro_rules! for_rows {
        ($kernel:ident: $($r:literal)*) => {
            match rows {
                $($r => $kernel::<$r> as TileFn,)*
                _ => $kernel::<STREAM_MAX_ROWS> as TileFn,
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    {
        match isa() {
            Isa::Avx512 => return for_rows!(tile_avx512: 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15),
            Isa::Avx2 => return for_rows!(tile_avx2: 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15),
            Isa::Sse | Isa::Generic => {}
        }
    }
    for_rows!(tile_generic: 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    /// The streamed path against burn's Linear, at widths that leave a partial panel and a
    /// partial column block, row counts 1, 3, 8, 14 and 16 (each its own kernel); above
    /// STREAM_MAX_ROWS the call goes to burn.
    #[test]
    fn matches_burn_linear() {
        let device = Device::flex();
        for (rows, k, n) in [
            (1, 7, 5),
            (3, 512, 3200),
            (14, 64, 300),
            (8, 40, 70),
            (16, 48, 33),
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
