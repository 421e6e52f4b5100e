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

use super::base::SharedOut;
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

    /// The panels as the slivers [`super::gemm::gemm_slivers`] reads, with their `[k, n]`:
    /// panel `p` is `d_in x 16`, `p * d_in * 16` floats on.
    pub(crate) fn slivers(&self) -> (&[f32], [usize; 2]) {
        (&self.panels, [self.d_in, self.d_out])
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
        assert!(
            x.len() >= rows * k,
            "streamed linear: {} inputs for {rows} x {k}",
            x.len()
        );
        // Written in order, reading the rows side by side.
        let mut xt = Vec::with_capacity(k * rows);
        for kk in 0..k {
            xt.extend((0..rows).map(|r| x[r * k + kk]));
        }
        let (tile, pair) = (tile_fn(rows), pair_fn(rows));
        // Each task writes its own columns of every row straight into the output.
        let mut out = vec![0f32; rows * n];
        let dst = SharedOut(out.as_mut_ptr());
        (0..n.div_ceil(COLUMN_BLOCK))
            .into_par_iter()
            .for_each(|blk| {
                let (c0, c1) = (blk * COLUMN_BLOCK, ((blk + 1) * COLUMN_BLOCK).min(n));
                let panel = |c: usize| {
                    let p = c / TILE_COLS;
                    &self.panels[p * k * TILE_COLS..(p + 1) * k * TILE_COLS]
                };
                let store = |c: usize, t: &Tile| {
                    let cols = (c1 - c).min(TILE_COLS);
                    for (r, tr) in t.iter().enumerate().take(rows) {
                        // SAFETY: row r's columns c..c + cols are inside out (c + cols <= c1 <= n,
                        // r < rows) and this block's alone.
                        unsafe {
                            std::ptr::copy_nonoverlapping(
                                tr.as_ptr(),
                                { dst }.0.add(r * n + c),
                                cols,
                            )
                        };
                    }
                };
                let mut c = c0;
                while c < c1 {
                    match pair {
                        Some(pair) if c + TILE_COLS < c1 => {
                            // SAFETY: pair_fn picked a kernel this CPU supports, for these rows;
                            // both panels are inside the weights (c + 16 < c1 <= d_out).
                            let [t0, t1] = unsafe { pair(&xt, panel(c), panel(c + TILE_COLS)) };
                            store(c, &t0);
                            store(c + TILE_COLS, &t1);
                            c += 2 * TILE_COLS;
                        }
                        _ => {
                            // SAFETY: tile_fn picked a kernel this CPU supports, for these rows.
                            let t = unsafe { tile(&xt, panel(c)) };
                            store(c, &t);
                            c += TILE_COLS;
                        }
                    }
                }
            });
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
        self.forward_act(linear, x, false)
    }

    /// `relu(linear.forward(x))`, as [`forward`](Self::forward).
    pub fn forward_relu(&self, linear: &Linear, x: Tensor<3>) -> Tensor<3> {
        self.forward_act(linear, x, true)
    }

    /// Up to [`STREAM_MAX_ROWS`] rows streamed; more on our AVX2 kernel reading the packed
    /// weights (a gemm packed all of them again every call: 13 MB for the decoder's
    /// feed-forward), else burn's linear.
    fn forward_act(&self, linear: &Linear, x: Tensor<3>, relu: bool) -> Tensor<3> {
        let fallback = |x| match relu {
            true => super::linear::linear_relu(linear, x),
            false => super::linear::linear(linear, x),
        };
        let streams = self.streams(&x);
        let [b, s, d] = x.dims();
        if d != self.weight.d_in || !(streams || super::gemm::slivers_run()) {
            return fallback(x);
        }
        let (rows, n) = (b * s, self.weight.d_out);
        let flop = 2 * (rows * d * n) as u64;
        let _span = profile::span(profile::linear_group(), flop);
        let Ok(data) = x.clone().into_data().convert::<f32>().try_into_vec::<f32>() else {
            return fallback(x);
        };
        let mut out = if streams {
            let mut out = self.weight.stream(&data, rows);
            if let Some(bias) = &self.bias {
                for row in out.chunks_exact_mut(n) {
                    for (v, b) in row.iter_mut().zip(bias) {
                        *v += b;
                    }
                }
            }
            out
        } else {
            // The bias first, then the product added to it, as burn's fused linear does.
            let mut out = match &self.bias {
                Some(bias) => bias.repeat(rows),
                None => vec![0f32; rows * n],
            };
            // SAFETY: out is rows x n row-major, data rows x d_in (d == d_in), read and added to.
            unsafe {
                super::gemm::gemm_slivers(
                    rows,
                    (out.as_mut_ptr(), n),
                    true,
                    (&data, 1, d),
                    self.weight.slivers(),
                    super::gemm::Parallelism::Rayon(0),
                );
            }
            out
        };
        if relu {
            // A select rather than `max`: a NaN stays NaN, as in torch's relu.
            for v in out.iter_mut() {
                *v = if *v < 0.0 { 0.0 } else { *v };
            }
        }
        Tensor::from_data(TensorData::new(out, [b, s, n]), &x.device())
    }

    /// Whether `x` streams (at most [`STREAM_MAX_ROWS`] rows of `d_in`); else a gemm
    /// ([`super::linear::linear`]) does the work.
    pub fn streams(&self, x: &Tensor<3>) -> bool {
        let [b, s, d] = x.dims();
        b * s <= STREAM_MAX_ROWS && d == self.weight.d_in
    }
}

/// Columns of one output tile of the streaming kernel: one AVX-512 register per row. Also the
/// AVX2 matrix kernel's tile width, so that it reads the panels as its slivers.
const TILE_COLS: usize = super::sgemm::NR;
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

/// The AVX-512 kernel on two panels at once (32 columns), for 8 to 14 rows: with one panel a
/// step is a load of weights and a broadcast per row for a multiply-add per row, and the
/// loads bound it (14 rows ran at 134 GFLOP/s from cache, 15.4 GB/s of weights from memory);
/// two panels halve the broadcasts per multiply-add. `2R` sums, two weight registers and a
/// broadcast: 31 of 32 at 14 rows. The same fused multiply-adds in the same order as
/// [`tile_avx512`]: the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile2_avx512<const R: usize>(xt: &[f32], p0: &[f32], p1: &[f32]) -> [Tile; 2] {
    use std::arch::x86_64::*;
    const { assert!(R <= PAIR_MAX_ROWS) };
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    let steps = xt
        .chunks_exact(R)
        .zip(p0.chunks_exact(TILE_COLS).zip(p1.chunks_exact(TILE_COLS)));
    for (xk, (w0, w1)) in steps {
        // SAFETY: w0 and w1 hold TILE_COLS = 16 floats each.
        let (w0, w1) = unsafe {
            _mm_prefetch::<_MM_HINT_T0>(w0.as_ptr().wrapping_add(PREFETCH_FLOATS).cast());
            _mm_prefetch::<_MM_HINT_T0>(w1.as_ptr().wrapping_add(PREFETCH_FLOATS).cast());
            (_mm512_loadu_ps(w0.as_ptr()), _mm512_loadu_ps(w1.as_ptr()))
        };
        for (a, &xv) in acc.iter_mut().zip(xk) {
            let x = _mm512_set1_ps(xv);
            a[0] = _mm512_fmadd_ps(x, w0, a[0]);
            a[1] = _mm512_fmadd_ps(x, w1, a[1]);
        }
    }
    let mut out = [[[0f32; TILE_COLS]; STREAM_MAX_ROWS]; 2];
    for (r, a) in acc.iter().enumerate() {
        for (h, v) in a.iter().enumerate() {
            // SAFETY: out[h][r] holds 16 floats.
            unsafe { _mm512_storeu_ps(out[h][r].as_mut_ptr(), *v) };
        }
    }
    out
}

/// The most rows [`tile2_avx512`] holds in registers, and the fewest it is used for.
#[cfg(target_arch = "x86_64")]
const PAIR_MAX_ROWS: usize = 14;
#[cfg(target_arch = "x86_64")]
const PAIR_MIN_ROWS: usize = 8;

type PairFn = unsafe fn(&[f32], &[f32], &[f32]) -> [Tile; 2];

/// The two-panel kernel for this many rows, where it runs (AVX-512, 8 to 14 rows).
fn pair_fn(rows: usize) -> Option<PairFn> {
    #[cfg(target_arch = "x86_64")]
    {
        if isa() == Isa::Avx512 && (PAIR_MIN_ROWS..=PAIR_MAX_ROWS).contains(&rows) {
            macro_rules! for_rows {
                ($($r:literal)*) => {
                    match rows {
                        $($r => Some(tile2_avx512::<$r> as PairFn),)*
                        _ => None,
                    }
                };
            }
            return for_rows!(8 9 10 11 12 13 14);
        }
    }
    let _ = rows;
    None
}

/// Rows of sums the AVX2 kernel holds in registers at once: two registers per row (16 columns),
/// two of weights and one broadcast, 15 of AVX2's 16.
#[cfg(target_arch = "x86_64")]
const AVX2_GROUP_ROWS: usize = 6;

/// Steps of `d_in` the AVX2 kernel takes per pass of its row groups: 64 steps of a panel (4 KiB)
/// stay in L1 while the later groups read them again, so the weights still come from memory
/// once.
#[cfg(target_arch = "x86_64")]
const AVX2_PASS_STEPS: usize = 64;

/// The AVX2 kernel in intrinsics. Sixteen columns of sums take two of AVX2's 16 registers per
/// row, so more than 6 rows do not fit (written as arrays, 14 rows' sums lived in memory: 7.9
/// GB/s of weights from cache): the rows go in groups of up to 6 over each run of
/// [`AVX2_PASS_STEPS`] steps, their sums kept in memory between runs. Each sum is still one fused
/// multiply-add per step in the order of `d_in`, as in [`tile_body`] and the AVX-512 kernel.
///
/// Only a run's first group reads its weights from memory, so every group asks for a share of
/// the next run's ahead of it, spread evenly over the run: the memory streams while the later
/// groups multiply (asked for by the first group alone, 14 rows took 0.42-0.54 ms from memory
/// per 512 x 3200 layer over six runs, against 0.40-0.44).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const R: usize>(xt: &[f32], panel: &[f32]) -> Tile {
    use std::arch::x86_64::*;
    let k = panel.len() / TILE_COLS;
    assert!(
        xt.len() >= k * R,
        "streamed linear: {} inputs for {k} x {R}",
        xt.len()
    );
    let mut sums = [[_mm256_setzero_ps(); 2]; R];
    // Groups as even as they come (14 rows: 5, 5, 4), the fewer loads per multiply-add.
    let groups = R.div_ceil(AVX2_GROUP_ROWS);
    let size = R.div_ceil(groups);
    for k0 in (0..k).step_by(AVX2_PASS_STEPS) {
        let k1 = (k0 + AVX2_PASS_STEPS).min(k);
        let run = Run {
            xt: &xt[k0 * R..k1 * R],
            rows: R,
            panel: &panel[k0 * TILE_COLS..k1 * TILE_COLS],
            // The next run's weights (past the panel's end: the next panel, which the next
            // call reads; a prefetch of any address is harmless).
            next: panel.as_ptr().wrapping_add(k1 * TILE_COLS),
        };
        for (j, r0) in (0..R).step_by(size).enumerate() {
            let group = &mut sums[r0..(r0 + size).min(R)];
            // SAFETY: AVX2 and FMA as this function; each kernel gets as many sums as its rows.
            unsafe {
                macro_rules! dispatch {
                    ($(($g:literal, $n:literal))*) => {
                        match (group.len(), groups) {
                            $(($g, $n) => group_avx2::<$g, $n>(&run, r0, j, group),)*
                            (g, n) => unreachable!("{g} rows in one of {n} groups"),
                        }
                    };
                }
                // Up to 6 rows in one group; 7-12 in two of 4-6 (and the second of 7 rows:
                // 3); 13-16 in three of 5 or 6, the last 3-5 (13: 5, 5, 3; 16: 6, 6, 4).
                dispatch!(
                    (1, 1)(2, 1)(3, 1)(4, 1)(5, 1)(6, 1)(3, 2)(4, 2)(5, 2)(6, 2)(3, 3)(4, 3)(5, 3)(
                        6, 3
                    )
                )
            }
        }
    }
    let mut out = [[0f32; TILE_COLS]; STREAM_MAX_ROWS];
    for (o, s) in out.iter_mut().zip(sums) {
        // SAFETY: o holds 16 floats.
        unsafe {
            _mm256_storeu_ps(o.as_mut_ptr(), s[0]);
            _mm256_storeu_ps(o.as_mut_ptr().add(8), s[1]);
        }
    }
    out
}

/// One run of steps of the AVX2 kernel: its inputs (`steps * rows` floats) and weights (`steps *
/// TILE_COLS`) and where the next run's weights start.
#[cfg(target_arch = "x86_64")]
struct Run<'a> {
    xt: &'a [f32],
    rows: usize,
    panel: &'a [f32],
    next: *const f32,
}

/// `G` rows of the AVX2 kernel, from row `r0`, over one run of a kernel with `N` row groups:
/// `sums` those rows' sums; group `j` of the run asks for its share of the next run's weights
/// (one 64-byte step of them every `N` steps).
///
/// Compiled on its own (never inlined), with the steps in blocks of `N` whose first step asks
/// for the next line: inlined into the kernel, with that test made once per step (a counter
/// and a branch), LLVM kept the sums of some row counts in memory, a load and a store around
/// every multiply-add (8, 10, 12 and 15 rows, groups of equal size; the timings are in
/// docs/cpu-kernels.md, inference item 19).
///
/// # Safety
/// The CPU must have AVX2 and FMA; `sums` must hold `G` rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn group_avx2<const G: usize, const N: usize>(
    run: &Run,
    r0: usize,
    j: usize,
    sums: &mut [[std::arch::x86_64::__m256; 2]],
) {
    use std::arch::x86_64::*;
    let (steps, rows) = (run.panel.len() / TILE_COLS, run.rows);
    assert!(r0 + G <= rows && run.xt.len() >= steps * rows && sums.len() >= G);
    let mut acc = [[_mm256_setzero_ps(); 2]; G];
    // Element by element, as measured (a `copy_from_slice` version ran no faster).
    #[allow(clippy::manual_memcpy)]
    for g in 0..G {
        acc[g] = sums[g];
    }
    let (w0, x0) = (run.panel.as_ptr(), run.xt.as_ptr().wrapping_add(r0));
    // One step: 16 columns of weights against G inputs. SAFETY (where used): step `$s` reads
    // TILE_COLS = 16 floats of the panel and G of the step's `rows` inputs from r0, inside the
    // slices by the assert.
    macro_rules! step {
        ($s:expr) => {{
            let s: usize = $s;
            let (w, x) = (w0.add(s * TILE_COLS), x0.add(s * rows));
            let (wa, wb) = (_mm256_loadu_ps(w), _mm256_loadu_ps(w.add(8)));
            for (g, a) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*x.add(g));
                a[0] = _mm256_fmadd_ps(b, wa, a[0]);
                a[1] = _mm256_fmadd_ps(b, wb, a[1]);
            }
        }};
    }
    // Step c = j * steps + s of the run's N * steps asks for the next run's step c / N when c is
    // a multiple of N: the first such step of this group is `first`.
    let c0 = j * steps;
    let first = ((N - c0 % N) % N).min(steps);
    let mut ahead = run.next.wrapping_add(c0.div_ceil(N) * TILE_COLS);
    let mut s = 0;
    // SAFETY: every step below is inside the run (s < steps).
    unsafe {
        while s < first {
            step!(s);
            s += 1;
        }
        while s + N <= steps {
            _mm_prefetch::<_MM_HINT_T0>(ahead.cast());
            ahead = ahead.wrapping_add(TILE_COLS);
            for i in 0..N {
                step!(s + i);
            }
            s += N;
        }
        if s < steps {
            _mm_prefetch::<_MM_HINT_T0>(ahead.cast());
        }
        while s < steps {
            step!(s);
            s += 1;
        }
    }
    sums[..G].copy_from_slice(&acc);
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
    /// partial column block, row counts 1, 3, 8, 11, 14 and 16 (each its own kernel; at AVX2
    /// in row groups, over runs of 64 steps of `d_in` and a partial one); above STREAM_MAX_ROWS
    /// the call goes to burn.
    #[test]
    fn matches_burn_linear() {
        let device = Device::flex();
        for (rows, k, n) in [
            (1, 7, 5),
            (3, 512, 3200),
            (14, 64, 300),
            (14, 200, 48),
            (11, 129, 20),
            (8, 40, 70),
            (16, 48, 33),
            (7, 150, 40),
            (12, 200, 20),
            (13, 131, 17),
            (15, 70, 16),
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

    /// Every row count's kernel at this CPU's instruction set gives the bits of the plain loop
    /// in the order of `d_in` (with fused multiply-adds where the kernel has them), at lengths
    /// that end runs of the AVX2 kernel part-way and start its later row groups between two of
    /// the steps that ask for weights ahead: a step skipped, repeated or taken out of order
    /// shows.
    #[test]
    fn kernels_give_the_fma_bits() {
        let (k, fill) = (200, |i: usize| ((i * 7919) % 211) as f32 / 53.0 - 2.0);
        let panel: Vec<f32> = (0..k * TILE_COLS).map(fill).collect();
        #[cfg(target_arch = "x86_64")]
        let fma = matches!(isa(), Isa::Avx2 | Isa::Avx512);
        #[cfg(not(target_arch = "x86_64"))]
        let fma = false;
        macro_rules! check {
            ($($r:literal)*) => {$({
                let xt: Vec<f32> = (0..k * $r).map(|i| fill(i + 17)).collect();
                // SAFETY: tile_fn's kernel runs on this CPU; xt holds k steps of the rows.
                let got = unsafe { tile_fn($r)(&xt, &panel) };
                let want = match fma {
                    true => tile_body::<$r, true>(&xt, &panel),
                    false => tile_body::<$r, false>(&xt, &panel),
                };
                for r in 0..$r {
                    for c in 0..TILE_COLS {
                        assert_eq!(
                            got[r][c].to_bits(),
                            want[r][c].to_bits(),
                            "{} rows: row {r}, column {c}",
                            $r
                        );
                    }
                }
            })*};
        }
        check!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16);
    }
}
