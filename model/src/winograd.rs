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

/// Channels per step of the transforms: fixed-size arrays the compiler vectorizes. Both
/// channel counts must be multiples of it ([`supports`]).
const LANES: usize = 16;
type Lanes = [f32; LANES];

/// Transformed input floats a block of tiles aims at (1 MiB).
const BLOCK_FLOATS: usize = 256 * 1024;

/// The fewest tiles in a block: each of the block's gemms packs a `cin x cout` weight matrix,
/// which this many rows of products repay.
const MIN_BLOCK_TILES: usize = 128;

/// Whether a 3x3 stride-1 convolution with these channel counts can take this path.
pub fn supports(cin: usize, cout: usize) -> bool {
    cin.is_multiple_of(LANES) && cout.is_multiple_of(LANES)
}

/// The 1D transforms of one tile size: `M` outputs from `N = M + 2` inputs. The 2D transforms
/// apply them to the columns, then to the rows.
trait Transform<const M: usize, const N: usize> {
    /// `Bt d`.
    fn input(d: &[Lanes; N]) -> [Lanes; N];
    /// `G g`.
    fn weight(g: [f32; 3]) -> [f32; N];
    /// `At m`.
    fn output(m: &[Lanes; N]) -> [Lanes; M];
}

/// F(2x2, 3x3).
struct F2;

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
}

/// F(4x4, 3x3).
struct F4;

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
}

/// Runs `f` compiled for the widest vector unit this CPU has: the transforms are plain arrays
/// of `LANES` floats, which the compiler turns into AVX-512 or AVX2 code only where it may.
fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { avx2(f) };
        }
    }
    f()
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

/// A 2D transform `T x Tt` of an `N x N` tile by a 1D transform `t` to `K` values: the
/// columns first, then the rows.
#[inline(always)]
fn transform_2d<const N: usize, const K: usize>(
    x: &[[Lanes; N]; N],
    t: impl Fn(&[Lanes; N]) -> [Lanes; K],
) -> [[Lanes; K]; K] {
    // t applied to column j gives column j of `T x`, held here transposed: cols[j][i].
    let mut cols = [[[0f32; LANES]; K]; N];
    let mut line = [[0f32; LANES]; N];
    for (j, c) in cols.iter_mut().enumerate() {
        for (l, r) in line.iter_mut().zip(x) {
            *l = r[j];
        }
        *c = t(&line);
    }
    let mut out = [[[0f32; LANES]; K]; K];
    for (i, o) in out.iter_mut().enumerate() {
        for (l, c) in line.iter_mut().zip(&cols) {
            *l = c[i];
        }
        *o = t(&line);
    }
    out
}

/// A tile size: which of the two transforms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    F2,
    F4,
}

/// A 3x3 convolution's weights transformed for one tile size: `[N²][cin][cout]`.
#[derive(Debug, Clone)]
pub struct Weights {
    tile: Tile,
    cin: usize,
    cout: usize,
    u: Vec<f32>,
}

impl Weights {
    /// `w`: the convolution's weights, `[cout][cin][3][3]`.
    pub fn new(w: &[f32], cin: usize, cout: usize, tile: Tile) -> Self {
        let u = match tile {
            Tile::F2 => transform_weights::<2, 4, F2>(w, cin, cout),
            Tile::F4 => transform_weights::<4, 6, F4>(w, cin, cout),
        };
        Self { tile, cin, cout, u }
    }
}

/// `U = G g Gt` for every channel pair, as `[N²][cin][cout]`. Training transforms the weights
/// at every step, so this is one parallel pass: a task takes [`LANES`] output channels, reads
/// their kernels in order and writes runs of `LANES` floats (one cache line) per point and input
/// channel. (Tasks by input channel, through a `[cin][N²][cout]` buffer and a second pass, read
/// each kernel row `cin · 9` floats from the last: 15 ms a step for layer4's 512x512 at F(2x2).)
fn transform_weights<const M: usize, const N: usize, T: Transform<M, N>>(
    w: &[f32],
    cin: usize,
    cout: usize,
) -> Vec<f32> {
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
                let at = (p * cin + ci) * cout + cos.start;
                // SAFETY: this task alone writes columns `cos` of u's rows; `at + cos.len()` ends
                // inside row `(p, ci)` of u (points · cin rows of cout floats).
                unsafe {
                    std::ptr::copy_nonoverlapping(r.as_ptr(), { out }.0.add(at), cos.len());
                }
            }
        }
    });
    u
}

/// A pointer that parallel tasks write disjoint elements through (here and in `cpu_conv`).
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub(crate) *mut f32);
// SAFETY: only used where every task writes its own elements (see the users).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// One NHWC image in, one out: shapes and the epilogue.
pub struct Conv<'a> {
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub cout: usize,
    pub weights: &'a Weights,
    pub bias: &'a [f32],
    pub relu: bool,
}

impl Conv<'_> {
    /// `relu?(conv3x3(x, pad 1) + bias + residual?)` for one image `x` (`h x w x cin`) into
    /// `out` (`h x w x cout`), blocks of tile rows in parallel. The slices must have those
    /// sizes (a caller's bug otherwise: it panics).
    pub fn run(&self, x: &[f32], residual: Option<&[f32]>, out: &mut [f32]) {
        let pixels = self.h * self.w;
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
        match self.weights.tile {
            Tile::F2 => self.run_tiles::<2, 4, F2>(x, residual, out),
            Tile::F4 => self.run_tiles::<4, 6, F4>(x, residual, out),
        }
    }

    /// Blocks of whole tile rows, in three passes each: the input transform by tile rows into
    /// `v` (`[tiles][N²][cin]`), one gemm per point over the block's tiles into `m`
    /// (`[N²][tiles][cout]`), and the output transform with the epilogue by tile rows. Each pass
    /// is split across rayon's threads, and so are the blocks.
    ///
    /// A gemm packs its transformed weight matrix on every call, so a block holds at least
    /// [`MIN_BLOCK_TILES`] tiles (the deep layers' maps are one block); beyond that, about
    /// [`BLOCK_FLOATS`] of transformed input, to stay in L2 on the wide maps.
    fn run_tiles<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        x: &[f32],
        residual: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let (w, cin, cout) = (self.w, self.cin, self.cout);
        let tw = w.div_ceil(M);
        let points = N * N;
        let block_tiles = (BLOCK_FLOATS / (points * cin)).max(MIN_BLOCK_TILES);
        let block_rows = block_tiles.div_ceil(tw);
        // What the patches read off the map (the padding).
        let zeros = vec![0f32; cin];
        out.par_chunks_mut(block_rows * M * w * cout)
            .enumerate()
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(v, m), (blk, dst)| {
                    let ty0 = blk * block_rows;
                    let tiles = (dst.len() / (w * cout)).div_ceil(M) * tw;
                    v.resize(tiles * points * cin, 0.0);
                    m.resize(points * tiles * cout, 0.0);
                    v.par_chunks_mut(tw * points * cin)
                        .enumerate()
                        .for_each(|(r, row)| {
                            wide(|| self.input_transform::<M, N, T>(x, &zeros, ty0 + r, row))
                        });
                    m.par_chunks_mut(tiles * cout)
                        .enumerate()
                        .for_each(|(p, dm)| {
                            let lhs = &v[p * cin..];
                            let rhs = &self.weights.u[p * cin * cout..(p + 1) * cin * cout];
                            // SAFETY: dm is tiles x cout row-major; lhs is tiles x cin with rows
                            // points * cin apart (the last row ends inside v); rhs is cin x cout
                            // row-major.
                            unsafe {
                                gemm::gemm(
                                    tiles,
                                    cout,
                                    cin,
                                    dm.as_mut_ptr(),
                                    1,
                                    cout as isize,
                                    false,
                                    lhs.as_ptr(),
                                    1,
                                    (points * cin) as isize,
                                    rhs.as_ptr(),
                                    1,
                                    cout as isize,
                                    0.0,
                                    1.0,
                                    false,
                                    false,
                                    false,
                                    gemm::Parallelism::None,
                                );
                            }
                        });
                    let res = residual.map(|r| &r[ty0 * M * w * cout..][..dst.len()]);
                    dst.par_chunks_mut(M * w * cout)
                        .enumerate()
                        .for_each(|(r, d)| {
                            let res = res.map(|res| &res[r * M * w * cout..][..d.len()]);
                            wide(|| self.output_transform::<M, N, T>(m, tiles, r, res, d));
                        });
                },
            );
    }

    /// `V = Bt d B` for the tiles of tile row `ty`, into `v` (`[tw][N²][cin]`).
    #[inline(always)]
    fn input_transform<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        x: &[f32],
        zeros: &[f32],
        ty: usize,
        v: &mut [f32],
    ) {
        let (h, w, cin) = (self.h, self.w, self.cin);
        for (tx, vt) in v.chunks_exact_mut(N * N * cin).enumerate() {
            // The N x N input patch: slices of cin channels (zeros off the map, the padding).
            let px = |i: usize, j: usize| -> &[f32] {
                let (y, xx) = ((M * ty + i) as isize - 1, (M * tx + j) as isize - 1);
                if y < 0 || xx < 0 || y >= h as isize || xx >= w as isize {
                    zeros
                } else {
                    &x[(y as usize * w + xx as usize) * cin..][..cin]
                }
            };
            let mut d = [[zeros; N]; N];
            for (i, dr) in d.iter_mut().enumerate() {
                for (j, dv) in dr.iter_mut().enumerate() {
                    *dv = px(i, j);
                }
            }
            let mut e = [[[0f32; LANES]; N]; N];
            for c0 in (0..cin).step_by(LANES) {
                for (er, dr) in e.iter_mut().zip(&d) {
                    for (ev, dv) in er.iter_mut().zip(dr) {
                        ev.copy_from_slice(&dv[c0..c0 + LANES]);
                    }
                }
                let tv = transform_2d(&e, T::input);
                for (p, val) in tv.iter().flatten().enumerate() {
                    vt[p * cin + c0..][..LANES].copy_from_slice(val);
                }
            }
        }
    }

    /// `Y = At M A` plus bias, residual and ReLU for tile row `ty`, into its output rows `dst`
    /// (`M` rows, fewer at the bottom edge).
    #[inline(always)]
    fn output_transform<const M: usize, const N: usize, T: Transform<M, N>>(
        &self,
        m: &[f32],
        tiles: usize,
        ty: usize,
        residual: Option<&[f32]>,
        dst: &mut [f32],
    ) {
        let (w, cout) = (self.w, self.cout);
        let (rows, tw) = (dst.len() / (w * cout), w.div_ceil(M));
        for tx in 0..tw {
            let t = ty * tw + tx;
            for c0 in (0..cout).step_by(LANES) {
                let mut e = [[[0f32; LANES]; N]; N];
                for (p, ev) in e.iter_mut().flatten().enumerate() {
                    ev.copy_from_slice(&m[(p * tiles + t) * cout + c0..][..LANES]);
                }
                let y = transform_2d(&e, T::output);
                let bias = &self.bias[c0..c0 + LANES];
                for (oy, yr) in y.iter().enumerate().take(rows) {
                    for (j, yv) in yr.iter().enumerate() {
                        let ox = M * tx + j;
                        if ox >= w {
                            break;
                        }
                        let at = (oy * w + ox) * cout + c0;
                        let o = &mut dst[at..at + LANES];
                        match residual {
                            Some(r) => {
                                for (((v, y), b), r) in
                                    o.iter_mut().zip(yv).zip(bias).zip(&r[at..at + LANES])
                                {
                                    *v = y + b + r;
                                }
                            }
                            None => {
                                for ((v, y), b) in o.iter_mut().zip(yv).zip(bias) {
                                    *v = y + b;
                                }
                            }
                        }
                        if self.relu {
                            for v in o.iter_mut() {
                                *v = v.max(0.0);
                            }
                        }
                    }
                }
            }
        }
    }
}
