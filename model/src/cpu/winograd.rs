//! Winograd's minimal filtering (Lavin & Gray 2016) for the trunk's 3x3 stride-1 convolutions:
//! each `m x m` block of outputs comes from an `n x n` patch of inputs (`n = m + 2`) with `n²`
//! multiplies per input-output channel pair instead of `9 m²`. The `n²` products are `n²` gemms
//! `[tiles, cin] x [cin, cout]`, one per point of the transformed tile. Two tile sizes:
//!
//! - `F2`, F(2x2, 3x3): 16 products for 4 outputs, 2.25 times fewer gemm flops than im2col;
//!   `Bt = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; ½ ½ ½; ½ -½ ½; 0 0 1]`,
//!   `At = [1 1 1 0; 0 1 -1 -1]`.
//! - `F4`, F(4x4, 3x3): 36 products for 16 outputs, 4 times fewer, on the points
//!   0, ±1, ±2 and ∞ (the matrices are written out in its transforms).
//!
//! In 2D: `V = Bt d B` (input), `U = G g Gt` (weights, once at load), `Y = At (U ⊙ V) A`. In
//! fp32 the transforms add rounding (more for F4's larger coefficients); the unit test holds both
//! within 1e-5 of im2col, and the parity tests the whole network to LeRobot's outputs.

use rayon::prelude::*;

use super::base::SharedOut;
use super::gemm::{Parallelism, gemm_into, gemm_slivers, slivers_run};
#[cfg(target_arch = "x86_64")]
use super::isa::{Isa, isa};
use super::sgemm::NR;

/// Channels per step of the transforms: fixed-size arrays the compiler vectorizes. Both
/// channel counts must be multiples of it ([`supports`]).
pub(super) const LANES: usize = 16;
pub(super) type Lanes = [f32; LANES];

/// The floats a block of tiles on one core aims at, transformed inputs and products together
/// (512 KiB, beside the weights in a 2 MiB L2).
const BLOCK_FLOATS: usize = 128 * 1024;

/// The fewest tiles in a block: each of the block's gemms packs a `cin x cout` weight matrix,
/// which this many rows of products repay.
const MIN_BLOCK_TILES: usize = 32;

/// Transformed weights up to this size (2 MiB) let each core run whole blocks: it reads all
/// of them for each block. Larger ones (layer3's and layer4's, 9.4 and 16.8 MB) are split by
/// point across the threads instead, one block for the whole map. Measured with
/// `cargo run -p act-model --example time_conv3x3`: at 64 channels blocks per core took
/// 3.3-3.9 ms against 6.2 split; at 128 they were even (3.2-3.3); at 256 and 512 they lost
/// (3.1-3.4 against 2.1-2.5, and 3.7 against 3.2).
const SMALL_WEIGHTS_FLOATS: usize = 512 * 1024;

/// Whether a 3x3 stride-1 convolution with these channel counts can take this path.
pub fn supports(cin: usize, cout: usize) -> bool {
    cin.is_multiple_of(LANES) && cout.is_multiple_of(LANES)
}

/// Whether maps of `h x w` pixels take the Winograd path: at least 256 pixels per image. On
/// fewer, im2col measured as fast or faster, also where a batch makes products of many tiles:
/// layer2 at 96x128 (8 images of 12x16) by Winograd in training took the camera recipe
/// (`configs/aloha_sim_vision_fast.toml`) from 4.0-4.3 to 2.5-3.8 steps/s at AVX-512 and gained
/// 1-2% at AVX2; layer3's input gradient at batch 8 (6x8 maps) took 6.1-6.3 ms against 3.8-4.4
/// by im2col.
pub(crate) fn takes(h: usize, w: usize) -> bool {
    h * w >= 256
}

/// F(4x4, 3x3), but F(2x2, 3x3) on layer4 (512 channels): there the two measured about as fast
/// (`cargo run -p act-model --example time_conv3x3`), and F(2x2, 3x3)'s transformed weights are
/// 16/9 of the originals instead of 36/9 (about 110 MB less for layer4).
pub(crate) fn winograd_tile(cout: usize) -> Tile {
    if cout >= 512 { Tile::F2 } else { Tile::F4 }
}

/// The 1D transforms of one tile size: `M` outputs from `N = M + 2` inputs. The 2D transforms
/// apply them to the columns, then to the rows. The weight gradient
/// ([`super::winograd_grad`]) runs the output and weight transforms backwards: their
/// transposes, `A dy` and `Gt m`.
pub(super) trait Transform<const M: usize, const N: usize> {
    /// `Bt d`.
    fn input(d: &[Lanes; N]) -> [Lanes; N];
    /// `G g`.
    fn weight(g: [f32; 3]) -> [f32; N];
    /// `At m`.
    fn output(m: &[Lanes; N]) -> [Lanes; M];
    /// `A dy`: an output tile's gradient onto the `N` points.
    fn output_t(dy: &[Lanes; M]) -> [Lanes; N];
    /// `Gt m`: the points' gradient onto the 3 taps.
    fn weight_t(m: &[Lanes; N]) -> [Lanes; 3];
}

/// F(2x2, 3x3).
pub(super) struct F2;

impl Transform<2, 4> for F2 {
    #[inline(always)]
    fn input(d: &[Lanes; 4]) -> [Lanes; 4] {
        let [d0, d1, d2, d3] = d;
        [
            lanes(|q| d0[q] - d2[q]),
            lanes(|q| d1[q] + d2[q]),
            lanes(|q| d2[q] - d1[q]),
            lanes(|q| d1[q] - d3[q]),
        ]
    }

    fn weight([g0, g1, g2]: [f32; 3]) -> [f32; 4] {
        [g0, 0.5 * (g0 + g1 + g2), 0.5 * (g0 - g1 + g2), g2]
    }

    #[inline(always)]
    fn output(m: &[Lanes; 4]) -> [Lanes; 2] {
        let [m0, m1, m2, m3] = m;
        [
            lanes(|q| m0[q] + m1[q] + m2[q]),
            lanes(|q| m1[q] - m2[q] - m3[q]),
        ]
    }

    #[inline(always)]
    fn output_t([d0, d1]: &[Lanes; 2]) -> [Lanes; 4] {
        [
            *d0,
            lanes(|q| d0[q] + d1[q]),
            lanes(|q| d0[q] - d1[q]),
            lanes(|q| -d1[q]),
        ]
    }

    #[inline(always)]
    fn weight_t([m0, m1, m2, m3]: &[Lanes; 4]) -> [Lanes; 3] {
        [
            lanes(|q| m0[q] + 0.5 * (m1[q] + m2[q])),
            lanes(|q| 0.5 * (m1[q] - m2[q])),
            lanes(|q| 0.5 * (m1[q] + m2[q]) + m3[q]),
        ]
    }
}

/// F(4x4, 3x3).
pub(super) struct F4;

impl Transform<4, 6> for F4 {
    /// `Bt = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0; 0 2 -1 -2 1 0;
    /// 0 4 0 -5 0 1]`.
    #[inline(always)]
    fn input(d: &[Lanes; 6]) -> [Lanes; 6] {
        let [d0, d1, d2, d3, d4, d5] = d;
        [
            lanes(|q| 4.0 * d0[q] - 5.0 * d2[q] + d4[q]),
            lanes(|q| d3[q] + d4[q] - 4.0 * (d1[q] + d2[q])),
            lanes(|q| d4[q] - d3[q] + 4.0 * (d1[q] - d2[q])),
            lanes(|q| d4[q] - d2[q] + 2.0 * (d3[q] - d1[q])),
            lanes(|q| d4[q] - d2[q] + 2.0 * (d1[q] - d3[q])),
            lanes(|q| 4.0 * d1[q] - 5.0 * d3[q] + d5[q]),
        ]
    }

    /// `G = [¼ 0 0; -⅙ -⅙ -⅙; -⅙ ⅙ -⅙; 1/24 1/12 ⅙; 1/24 -1/12 ⅙; 0 0 1]`.
    fn weight([g0, g1, g2]: [f32; 3]) -> [f32; 6] {
        [
            g0 / 4.0,
            -(g0 + g1 + g2) / 6.0,
            -(g0 - g1 + g2) / 6.0,
            g0 / 24.0 + g1 / 12.0 + g2 / 6.0,
            g0 / 24.0 - g1 / 12.0 + g2 / 6.0,
            g2,
        ]
    }

    /// `At = [1 1 1 1 1 0; 0 1 -1 2 -2 0; 0 1 1 4 4 0; 0 1 -1 8 -8 1]`.
    #[inline(always)]
    fn output(m: &[Lanes; 6]) -> [Lanes; 4] {
        let [m0, m1, m2, m3, m4, m5] = m;
        [
            lanes(|q| m0[q] + m1[q] + m2[q] + m3[q] + m4[q]),
            lanes(|q| m1[q] - m2[q] + 2.0 * (m3[q] - m4[q])),
            lanes(|q| m1[q] + m2[q] + 4.0 * (m3[q] + m4[q])),
            lanes(|q| m1[q] - m2[q] + 8.0 * (m3[q] - m4[q]) + m5[q]),
        ]
    }

    #[inline(always)]
    fn output_t([d0, d1, d2, d3]: &[Lanes; 4]) -> [Lanes; 6] {
        [
            *d0,
            lanes(|q| d0[q] + d1[q] + d2[q] + d3[q]),
            lanes(|q| d0[q] - d1[q] + d2[q] - d3[q]),
            lanes(|q| d0[q] + 2.0 * d1[q] + 4.0 * d2[q] + 8.0 * d3[q]),
            lanes(|q| d0[q] - 2.0 * d1[q] + 4.0 * d2[q] - 8.0 * d3[q]),
            *d3,
        ]
    }

    #[inline(always)]
    fn weight_t([m0, m1, m2, m3, m4, m5]: &[Lanes; 6]) -> [Lanes; 3] {
        [
            lanes(|q| m0[q] / 4.0 - (m1[q] + m2[q]) / 6.0 + (m3[q] + m4[q]) / 24.0),
            lanes(|q| (m2[q] - m1[q]) / 6.0 + (m3[q] - m4[q]) / 12.0),
            lanes(|q| (m3[q] + m4[q] - m1[q] - m2[q]) / 6.0 + m5[q]),
        ]
    }
}

/// Work that [`wide`] compiles for the widest vector unit this CPU has: the transforms are
/// plain arrays of `LANES` floats, which the compiler turns into AVX-512 or AVX2 code only
/// where it may. `run` must be `#[inline(always)]`, so that its body lands inside the
/// `#[target_feature]` functions below. (A closure handed to such a function is compiled on its
/// own, for the baseline's SSE, wherever the compiler does not inline it, and it did not: the
/// transforms ran on 4 lanes at AVX2 and AVX-512 alike.)
pub(super) trait Wide {
    type Output;
    fn run(self) -> Self::Output;
}

/// `work.run()` compiled for AVX-512 or AVX2 where the CPU has it ([`isa`]).
pub(super) fn wide<W: Wide>(work: W) -> W::Output {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<W: Wide>(work: W) -> W::Output {
            work.run()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<W: Wide>(work: W) -> W::Output {
            work.run()
        }
        match isa() {
            // SAFETY: `isa` is at most what the CPU has: AVX-512F here.
            Isa::Avx512 => return unsafe { avx512(work) },
            // SAFETY: as above, AVX2 and FMA.
            Isa::Avx2 => return unsafe { avx2(work) },
            Isa::Sse | Isa::Generic => {}
        }
    }
    work.run()
}

/// One tile's transform for [`TileRow`]: the `N²` points of tile `[img, ty, tx]` of the NHWC
/// maps `src` (`[h, w, c]` each) into `out` (`[N²][c]`).
pub(super) trait TileOp<const M: usize, const N: usize, T> {
    fn tile(src: &[f32], zeros: &[f32], dims: [usize; 3], at: [usize; 3], out: &mut [f32]);
}

/// The input transform, `Bt d B` ([`input_tile`]).
pub(super) struct Input;

impl<const M: usize, const N: usize, T: Transform<M, N>> TileOp<M, N, T> for Input {
    #[inline(always)]
    fn tile(src: &[f32], zeros: &[f32], dims: [usize; 3], at: [usize; 3], out: &mut [f32]) {
        input_tile::<M, N, T>(src, zeros, dims, at, out)
    }
}

/// `Op`'s transforms of one tile row (tile row `ty` of image `img`) into `row` (`[tiles of the
/// row][N²][c]`).
pub(super) struct TileRow<'a, const M: usize, const N: usize, T, Op> {
    pub src: &'a [f32],
    pub zeros: &'a [f32],
    /// `[h, w, c]`.
    pub dims: [usize; 3],
    /// `[img, ty]`.
    pub at: [usize; 2],
    pub row: &'a mut [f32],
    pub op: std::marker::PhantomData<(T, Op)>,
}

impl<const M: usize, const N: usize, T: Transform<M, N>, Op: TileOp<M, N, T>> Wide
    for TileRow<'_, M, N, T, Op>
{
    type Output = ();
    #[inline(always)]
    fn run(self) {
        let [img, ty] = self.at;
        let c = self.dims[2];
        for (tx, out) in self.row.chunks_exact_mut(N * N * c).enumerate() {
            Op::tile(self.src, self.zeros, self.dims, [img, ty, tx], out);
        }
    }
}

/// The output transforms and epilogue of one tile row from its products `m`
/// (`[tiles of the row][N²][cout]`) into its output rows `dst` (and the residual's `res`).
struct OutputRow<'a, const M: usize, const N: usize, T> {
    conv: &'a Conv<'a>,
    m: &'a [f32],
    res: Option<&'a [f32]>,
    dst: &'a mut [f32],
    transform: std::marker::PhantomData<T>,
}

impl<const M: usize, const N: usize, T: Transform<M, N>> Wide for OutputRow<'_, M, N, T> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        let per_tile = N * N * self.conv.cout;
        for (tx, mt) in self.m.chunks_exact(per_tile).enumerate() {
            self.conv.output_tile::<M, N, T>(mt, tx, self.res, self.dst);
        }
    }
}

/// One vector of lanes, `f` lane by lane. A plain loop, not `std::array::from_fn`, which the
/// compiler left as a call with the array in memory.
#[inline(always)]
fn lanes(f: impl Fn(usize) -> f32) -> Lanes {
    let mut l = [0f32; LANES];
    for (q, v) in l.iter_mut().enumerate() {
        *v = f(q);
    }
    l
}

/// `LANES` floats of `x` from `at`.
#[inline(always)]
pub(super) fn load(x: &[f32], at: usize) -> Lanes {
    let mut l = [0f32; LANES];
    l.copy_from_slice(&x[at..at + LANES]);
    l
}

thread_local! {
    /// Each thread's block buffers, kept between calls (and grown, never shrunk).
    static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// `f` on `len` floats of this thread's scratch. The buffer is taken out of the thread-local
/// while `f` runs, so a call nested on the same thread (rayon runs other tasks while it waits)
/// gets a buffer of its own. The contents are whatever an earlier call left.
pub(super) fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = SCRATCH.take();
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let r = f(&mut buf[..len]);
    SCRATCH.set(buf);
    r
}

/// A tile size: which of the two transforms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    F2,
    F4,
}

impl Tile {
    /// `M`: the outputs along a tile's side.
    pub(super) fn m(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
        }
    }

    /// `N²`: the points of a transformed tile (`N = M + 2`).
    pub(super) fn points(self) -> usize {
        (self.m() + 2).pow(2)
    }
}

/// A 3x3 convolution's weights transformed for one tile size: per point a `cin x cout` matrix,
/// row-major (`[N²][cin][cout]`), or where our AVX2 kernel runs ([`slivers_run`]) in its
/// 16-column slivers of all `cin` steps (`[N²][cout / 16][cin][16]`), which it reads as they
/// lie: the blocks' products are a few dozen tiles each, and packing the point's weights again
/// for every block (as row-major weights need) is then a large part of the work.
#[derive(Debug, Clone)]
pub struct Weights {
    tile: Tile,
    cin: usize,
    cout: usize,
    slivers: bool,
    u: Vec<f32>,
}

impl Weights {
    /// `w`: the convolution's weights, `[cout][cin][3][3]`.
    pub fn new(w: &[f32], cin: usize, cout: usize, tile: Tile) -> Self {
        let slivers = slivers_run();
        let u = match tile {
            Tile::F2 => transform_weights::<2, 4, F2>(w, cin, cout, slivers),
            Tile::F4 => transform_weights::<4, 6, F4>(w, cin, cout, slivers),
        };
        Self {
            tile,
            cin,
            cout,
            slivers,
            u,
        }
    }
}

/// `U = G g Gt` for every channel pair, as `[N²][cin][cout]` or, with `slivers`, as
/// `[N²][cout / 16][cin][16]` ([`Weights`]). Training transforms the weights at every step, so
/// this is one parallel pass: a task takes [`LANES`] output channels, reads their kernels in
/// order and writes runs of `LANES` floats (one cache line) per point and input channel: a row
/// of the task's sliver. (Tasks by input channel, through a `[cin][N²][cout]` buffer and a
/// second pass, read each kernel row `cin · 9` floats from the last: 15 ms a step for layer4's
/// 512x512 at F(2x2).)
fn transform_weights<const M: usize, const N: usize, T: Transform<M, N>>(
    w: &[f32],
    cin: usize,
    cout: usize,
    slivers: bool,
) -> Vec<f32> {
    const { assert!(LANES == NR) };
    let points = N * N;
    let mut u = vec![0f32; points * cin * cout];
    let out = SharedOut(u.as_mut_ptr());
    (0..cout.div_ceil(LANES)).into_par_iter().for_each(|block| {
        let cos = block * LANES..((block + 1) * LANES).min(cout);
        let mut run = [[0f32; LANES]; 36];
        for ci in 0..cin {
            for (l, co) in cos.clone().enumerate() {
                let g = &w[(co * cin + ci) * 9..][..9];
                // G g (N x 3), column by column, then (G g) Gt row by row.
                let cols: [[f32; N]; 3] =
                    std::array::from_fn(|kx| T::weight([g[kx], g[3 + kx], g[6 + kx]]));
                for i in 0..N {
                    let row = T::weight([cols[0][i], cols[1][i], cols[2][i]]);
                    for (j, v) in row.into_iter().enumerate() {
                        run[i * N + j][l] = v;
                    }
                }
            }
            for (p, r) in run.iter().enumerate().take(points) {
                let at = if slivers {
                    p * cin * cout + (block * cin + ci) * LANES
                } else {
                    (p * cin + ci) * cout + cos.start
                };
                // SAFETY: this task alone writes columns `cos` of u's rows (row-major: in row
                // `(p, ci)` of points · cin rows of cout floats; in slivers: row `ci` of point
                // p's sliver `block`, cout being whole slivers), inside u.
                unsafe {
                    std::ptr::copy_nonoverlapping(r.as_ptr(), { out }.0.add(at), cos.len());
                }
            }
        }
    });
    u
}

/// The floats a run's buffers should take (4 MiB): small maps go several images a run (four of
/// layer1's 24x32 at 96x128), a 480x640 image of any layer one a run. Two 480x640 images a run
/// (layer2's buffers 22 MB instead of 11) measured slower: 273-306 ms against 249-265 for the
/// trunk's training forward at 2 x 480x640 (`time_backbone_train`, AVX2). The unit tests use a
/// small bound so that they see runs of one image and of several.
#[cfg(not(test))]
const RUN_FLOATS: usize = 1024 * 1024;
#[cfg(test)]
const RUN_FLOATS: usize = 80 * 1024;

impl Weights {
    /// How many `h x w` images one run takes at most ([`Conv::run`] goes through a batch in
    /// runs of that many): as many as keep a run's buffers within [`RUN_FLOATS`], at least one.
    pub fn images_per_run(&self, h: usize, w: usize) -> usize {
        let m = self.tile.m();
        let per_image = h.div_ceil(m) * w.div_ceil(m) * self.tile.points() * (self.cin + self.cout);
        (RUN_FLOATS / per_image.max(1)).max(1)
    }
}

/// NHWC images in, as many out: shapes and the epilogue.
pub struct Conv<'a> {
    /// Images of `h x w` pixels, one after the other in the slices [`Conv::run`] takes: their
    /// tiles go through the same per-point products, so a batch of small maps (training's deep
    /// layers) makes products of many rows and reads the transformed weights once, not once
    /// per image.
    pub images: usize,
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub cout: usize,
    pub weights: &'a Weights,
    pub bias: &'a [f32],
    pub relu: bool,
}

impl Conv<'_> {
    /// `relu?(conv3x3(x, pad 1) + bias + residual?)` for the images `x` (`images x h x w x
    /// cin`) into `out` (`images x h x w x cout`), in runs of [`Weights::images_per_run`]
    /// images, each in blocks of tile rows in parallel. The slices must have those sizes (a
    /// caller's bug otherwise: it panics).
    pub fn run(&self, x: &[f32], residual: Option<&[f32]>, out: &mut [f32]) {
        let pixels = self.images * self.h * self.w;
        assert_eq!(x.len(), pixels * self.cin, "winograd: input size");
        assert_eq!(out.len(), pixels * self.cout, "winograd: output size");
        assert!(
            residual.is_none_or(|r| r.len() == out.len()),
            "winograd: residual size"
        );
        assert_eq!(
            (self.weights.cin, self.weights.cout),
            (self.cin, self.cout),
            "winograd: weights for other channel counts"
        );
        let group = self.weights.images_per_run(self.h, self.w);
        let (img_in, img_out) = (self.h * self.w * self.cin, self.h * self.w * self.cout);
        for (g, dst) in out.chunks_mut(group * img_out).enumerate() {
            let images = dst.len() / img_out;
            let at = g * group;
            let run = Conv { images, ..*self };
            let x = &x[at * img_in..(at + images) * img_in];
            let res = residual.map(|r| &r[at * img_out..(at + images) * img_out]);
            match self.weights.tile {
                Tile::F2 => run.run_tiles::<2, 4, F2>(x, res, dst),
                Tile::F4 => run.run_tiles::<4, 6, F4>(x, res, dst),
            }
        }
    }

    /// Blocks of whole tile rows (each image's `ceil(h / M)` tile rows after the one
    /// before's), each in three passes: the input transform into `v` (`[tiles][N²][cin]`), one
    /// gemm per point into `m` (`[tiles][N²][cout]`), and the output transform with the
    /// epilogue. Both buffers hold a tile's values together, so the transforms read and write
    /// each tile in one run, and a block's two buffers stay in the L2 cache of the core that
    /// fills and drains them.
    ///
    /// Where the images have enough tile rows, each block is one rayon task and runs its
    /// passes on one core (its gemms single-threaded). The deep layers' maps are a few tile
    /// rows of many channels: there one block holds all of them, and each pass is split across
    /// the threads (the gemms by point, each thread packing only its points' weights).
    fn run_tiles<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        x: &[f32],
        residual: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let (cin, cout) = (self.cin, self.cout);
        let (th, tw) = (self.images * self.h.div_ceil(M), self.w.div_ceil(M));
        let per_tile = N * N * (cin + cout);
        let threads = rayon::current_num_threads().max(1);
        // Tile rows whose buffers fit BLOCK_FLOATS, but at least MIN_BLOCK_TILES tiles.
        let rows = (BLOCK_FLOATS / (per_tile * tw))
            .max(MIN_BLOCK_TILES.div_ceil(tw))
            .max(1);
        let zeros = vec![0f32; cin];
        let small_weights = N * N * cin * cout <= SMALL_WEIGHTS_FLOATS;
        let dst = SharedOut(out.as_mut_ptr());
        if small_weights && rows * threads <= th {
            // Equal blocks, as many as the map allows at that size.
            let blocks = th.div_ceil(rows);
            let rows = th.div_ceil(blocks);
            (0..blocks).into_par_iter().for_each(|b| {
                let t = b * rows..((b + 1) * rows).min(th);
                with_scratch(t.len() * tw * per_tile, |scratch| {
                    self.block::<M, N, T>(x, &zeros, t, residual, dst, scratch, false)
                });
            });
        } else {
            with_scratch(th * tw * per_tile, |scratch| {
                self.block::<M, N, T>(x, &zeros, 0..th, residual, dst, scratch, true)
            });
        }
    }

    /// The three passes for the tile rows `t` (counted over all images), in order on this
    /// thread, or each split across the threads when `parallel`; their output rows (and the
    /// residual's) are read and written in `out` and `residual`, the whole slices.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn block<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        x: &[f32],
        zeros: &[f32],
        t: std::ops::Range<usize>,
        residual: Option<&[f32]>,
        out: SharedOut,
        scratch: &mut [f32],
        parallel: bool,
    ) {
        let (h, w, cin, cout) = (self.h, self.w, self.cin, self.cout);
        let points = N * N;
        let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
        let tiles = t.len() * tw;
        let (v, m) = scratch.split_at_mut(tiles * points * cin);
        let m = &mut m[..tiles * points * cout];
        let input = |r: usize, row: &mut [f32]| {
            wide(TileRow::<M, N, T, Input> {
                src: x,
                zeros,
                dims: [h, w, cin],
                at: [(t.start + r) / th, (t.start + r) % th],
                row,
                op: std::marker::PhantomData,
            })
        };
        let gemm = |p: usize, v: &[f32], m: SharedOut| {
            // SAFETY: m holds tiles x points x cout floats, and point p's product is row t's
            // cout floats from t * points * cout + p * cout: inside m, apart from every other
            // point's.
            unsafe {
                let (dst, lhs) = (
                    ({ m }.0.add(p * cout), points * cout),
                    (&v[p * cin..], 1, points * cin),
                );
                let u = &self.weights.u[p * cin * cout..][..cin * cout];
                if self.weights.slivers {
                    gemm_slivers(tiles, dst, false, lhs, (u, [cin, cout]), Parallelism::None);
                } else {
                    gemm_into([tiles, cout, cin], dst, false, lhs, (u, 1, cout), false);
                }
            }
        };
        // Tile row r's output rows: up to M of its image's, fewer at the image's bottom edge.
        let output = |m: &[f32], r: usize| {
            let (img, ty) = ((t.start + r) / th, (t.start + r) % th);
            let (y0, y1) = (img * h + ty * M, img * h + (ty * M + M).min(h));
            let span = y0 * w * cout..y1 * w * cout;
            let res = residual.map(|res| &res[span.clone()]);
            // SAFETY: rows y0..y1 of image img, inside out (the caller's images x h x w x cout
            // floats); no other tile row's output rows overlap them, and no one else reads
            // them while this runs.
            let dst =
                unsafe { std::slice::from_raw_parts_mut({ out }.0.add(span.start), span.len()) };
            wide(OutputRow::<M, N, T> {
                conv: self,
                m: &m[r * tw * points * cout..][..tw * points * cout],
                res,
                dst,
                transform: std::marker::PhantomData,
            })
        };
        let mp = SharedOut(m.as_mut_ptr());
        if parallel {
            v.par_chunks_mut(tw * points * cin)
                .enumerate()
                .for_each(|(r, row)| input(r, row));
            (0..points).into_par_iter().for_each(|p| gemm(p, v, mp));
            let m = &*m;
            (0..t.len()).into_par_iter().for_each(|r| output(m, r));
        } else {
            for (r, row) in v.chunks_mut(tw * points * cin).enumerate() {
                input(r, row);
            }
            for p in 0..points {
                gemm(p, v, mp);
            }
            for r in 0..t.len() {
                output(m, r);
            }
        }
    }

    /// `Y = At m A` plus bias, residual and ReLU for tile column `tx` of one tile row, from its
    /// products `mt` (`[N²][cout]`) into the row's output rows `dst` (`M` rows, fewer at the
    /// bottom edge; `residual` the same rows).
    #[inline(always)]
    fn output_tile<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        mt: &[f32],
        tx: usize,
        residual: Option<&[f32]>,
        dst: &mut [f32],
    ) {
        let (w, cout) = (self.w, self.cout);
        let rows = dst.len() / (w * cout);
        // Plain loops, as in `input_tile`.
        let mut r = [[[0f32; LANES]; M]; N];
        for c0 in (0..cout).step_by(LANES) {
            for (i, ri) in r.iter_mut().enumerate() {
                let mut row = [[0f32; LANES]; N];
                for (j, v) in row.iter_mut().enumerate() {
                    *v = load(&mt[(i * N + j) * cout..], c0);
                }
                *ri = T::output(&row);
            }
            let bias = load(self.bias, c0);
            for b in 0..M.min(w - M * tx) {
                let ox = M * tx + b;
                let mut col = [[0f32; LANES]; N];
                for (v, ri) in col.iter_mut().zip(&r) {
                    *v = ri[b];
                }
                let col = T::output(&col);
                for (a, y) in col.iter().enumerate().take(rows) {
                    let at = (a * w + ox) * cout + c0;
                    let mut o = lanes(|q| y[q] + bias[q]);
                    if let Some(res) = residual {
                        let rv = load(res, at);
                        o = lanes(|q| o[q] + rv[q]);
                    }
                    if self.relu {
                        o = lanes(|q| o[q].max(0.0));
                    }
                    dst[at..at + LANES].copy_from_slice(&o);
                }
            }
        }
    }
}

/// `V = Bt d B` for tile `(ty, tx)` of image `img` of the NHWC images `x` (`h x w x cin`
/// each) into `vt` (`[N²][cin]`): each patch row transformed, then each column of those.
#[inline(always)]
pub(super) fn input_tile<const M: usize, const N: usize, T: Transform<M, N>>(
    x: &[f32],
    zeros: &[f32],
    [h, w, cin]: [usize; 3],
    [img, ty, tx]: [usize; 3],
    vt: &mut [f32],
) {
    // The N x N input patch: slices of cin channels (zeros off the image, the padding,
    // also where the next or the last image lies).
    let mut d = [[zeros; N]; N];
    for (i, dr) in d.iter_mut().enumerate() {
        let y = (M * ty + i) as isize - 1;
        for (j, dv) in dr.iter_mut().enumerate() {
            let xx = (M * tx + j) as isize - 1;
            if y >= 0 && xx >= 0 && (y as usize) < h && (xx as usize) < w {
                *dv = &x[((img * h + y as usize) * w + xx as usize) * cin..][..cin];
            }
        }
    }
    // Plain loops into arrays the compiler keeps in registers and on the stack: built by
    // `std::array::from_fn`, the arrays went through calls to memcpy at AVX2 (a fifth of
    // layer1's time), and a zeroed array filled in per step had been a memset.
    let mut r = [[[0f32; LANES]; N]; N];
    for c0 in (0..cin).step_by(LANES) {
        for (ri, di) in r.iter_mut().zip(&d) {
            let mut row = [[0f32; LANES]; N];
            for (v, dj) in row.iter_mut().zip(di) {
                *v = load(dj, c0);
            }
            *ri = T::input(&row);
        }
        for k in 0..N {
            let mut col = [[0f32; LANES]; N];
            for (v, ri) in col.iter_mut().zip(&r) {
                *v = ri[k];
            }
            for (i, c) in T::input(&col).iter().enumerate() {
                vt[(i * N + k) * cin + c0..][..LANES].copy_from_slice(c);
            }
        }
    }
}
