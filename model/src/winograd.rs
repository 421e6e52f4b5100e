//! Winograd's F(2x2, 3x3) for the trunk's 3x3 stride-1 convolutions (Lavin & Gray 2016): each
//! 2x2 block of outputs from a 4x4 patch of inputs with 16 multiplies per input-output channel
//! pair instead of 36, so 2.25 times fewer gemm flops. The 16 products are 16 gemms
//! `[tiles, cin] x [cin, cout]`, one per point of the transformed 4x4 tile.
//!
//!   input:  V = Bt d B,   Bt = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]
//!   weight: U = G g Gt,   G  = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1]
//!   output: Y = At M A,   At = [1 1 1 0; 0 1 -1 -1]
//!
//! In fp32 the transforms add rounding on the order of 1e-6 relative; the parity tests hold the
//! result to LeRobot's outputs.

use rayon::prelude::*;

/// Output tiles (2x2 pixels each) per block of work.
const TILES_PER_BLOCK: usize = 64;

/// Channels per step of the transforms: fixed-size arrays the compiler vectorizes.
const LANES: usize = 16;
type Lanes = [f32; LANES];

/// The transformed weights of a 3x3 convolution: `[16][cin][cout]`.
pub fn transform_weights(w: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut u = vec![0f32; 16 * cin * cout];
    for co in 0..cout {
        for ci in 0..cin {
            let g = |ky: usize, kx: usize| w[((co * cin + ci) * 3 + ky) * 3 + kx];
            // G g: 4 x 3, column by column.
            let cols: [[f32; 4]; 3] = std::array::from_fn(|kx| {
                let (g0, g1, g2) = (g(0, kx), g(1, kx), g(2, kx));
                [g0, 0.5 * (g0 + g1 + g2), 0.5 * (g0 - g1 + g2), g2]
            });
            let t: [[f32; 3]; 4] = std::array::from_fn(|i| std::array::from_fn(|kx| cols[kx][i]));
            // (G g) Gt: 4 x 4.
            for (i, r) in t.iter().enumerate() {
                let row = [
                    r[0],
                    0.5 * (r[0] + r[1] + r[2]),
                    0.5 * (r[0] - r[1] + r[2]),
                    r[2],
                ];
                for (j, v) in row.into_iter().enumerate() {
                    u[((i * 4 + j) * cin + ci) * cout + co] = v;
                }
            }
        }
    }
    u
}

/// One NHWC image in, one out: shapes and the epilogue.
pub struct Conv<'a> {
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub cout: usize,
    pub weights: &'a [f32],
    pub bias: &'a [f32],
    pub relu: bool,
}

impl Conv<'_> {
    /// `relu?(conv3x3(x, pad 1) + bias + residual?)` for one image `x` (`h x w x cin`) into
    /// `out` (`h x w x cout`), tile rows in parallel.
    pub fn run(&self, x: &[f32], residual: Option<&[f32]>, out: &mut [f32]) {
        let (h, w, cin, cout) = (self.h, self.w, self.cin, self.cout);
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        let threads = rayon::current_num_threads().max(1);
        // Blocks of whole tile rows, at least TILES_PER_BLOCK tiles each so that packing the
        // 16 weight matrices (once per block) stays small beside the products. A map with too
        // few tiles for two blocks per thread is one block, and the gemm crate splits its
        // columns across the threads instead.
        let single = th * tw < 2 * threads * TILES_PER_BLOCK;
        let tile_rows = if single {
            th
        } else {
            TILES_PER_BLOCK
                .div_ceil(tw)
                .clamp(1, th.div_ceil(2 * threads))
        };
        let par = if single {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        let row_floats = 2 * tile_rows * w * cout;
        out.par_chunks_mut(row_floats).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(v, m), (blk, dst)| {
                let ty0 = blk * tile_rows;
                let rows = dst.len() / (w * cout);
                let tiles = rows.div_ceil(2) * tw;
                v.resize(16 * tiles * cin, 0.0);
                m.resize(16 * tiles * cout, 0.0);
                self.input_transform(x, ty0, rows.div_ceil(2), v);
                for p in 0..16 {
                    let lhs = &v[p * tiles * cin..(p + 1) * tiles * cin];
                    let rhs = &self.weights[p * cin * cout..(p + 1) * cin * cout];
                    let dm = &mut m[p * tiles * cout..(p + 1) * tiles * cout];
                    // SAFETY: dm is tiles x cout, lhs tiles x cin, rhs cin x cout, all
                    // row-major and exactly those lengths.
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
                            cin as isize,
                            rhs.as_ptr(),
                            1,
                            cout as isize,
                            0.0,
                            1.0,
                            false,
                            false,
                            false,
                            par,
                        );
                    }
                }
                let res = residual.map(|r| &r[2 * ty0 * w * cout..][..dst.len()]);
                self.output_transform(m, tiles, rows, res, dst);
            },
        );
    }

    /// `V = Bt d B` for tile rows `ty0..ty0 + n_rows`, into `v` (`[16][tiles][cin]`).
    fn input_transform(&self, x: &[f32], ty0: usize, n_rows: usize, v: &mut [f32]) {
        let (h, w, cin) = (self.h, self.w, self.cin);
        let tw = w.div_ceil(2);
        let tiles = n_rows * tw;
        let zeros = vec![0f32; cin];
        for t in 0..tiles {
            let (ty, tx) = (ty0 + t / tw, t % tw);
            // The 4x4 input patch, row by row: slices of cin channels (zeros off the map).
            let px = |i: usize, j: usize| -> &[f32] {
                let (y, xx) = ((2 * ty + i) as isize - 1, (2 * tx + j) as isize - 1);
                if y < 0 || xx < 0 || y >= h as isize || xx >= w as isize {
                    &zeros
                } else {
                    &x[(y as usize * w + xx as usize) * cin..][..cin]
                }
            };
            let d: [[&[f32]; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| px(i, j)));
            for c0 in (0..cin).step_by(LANES) {
                let l = (cin - c0).min(LANES);
                let mut e = [[[0f32; LANES]; 4]; 4];
                for (er, dr) in e.iter_mut().zip(&d) {
                    for (ev, dv) in er.iter_mut().zip(dr) {
                        ev[..l].copy_from_slice(&dv[c0..c0 + l]);
                    }
                }
                // Bt d, then (Bt d) B.
                let mut b = [[[0f32; LANES]; 4]; 4];
                for j in 0..4 {
                    b[0][j] = sub(&e[0][j], &e[2][j]);
                    b[1][j] = add(&e[1][j], &e[2][j]);
                    b[2][j] = sub(&e[2][j], &e[1][j]);
                    b[3][j] = sub(&e[1][j], &e[3][j]);
                }
                for (i, r) in b.iter().enumerate() {
                    let row = [
                        sub(&r[0], &r[2]),
                        add(&r[1], &r[2]),
                        sub(&r[2], &r[1]),
                        sub(&r[1], &r[3]),
                    ];
                    for (j, val) in row.iter().enumerate() {
                        let at = ((i * 4 + j) * tiles + t) * cin + c0;
                        v[at..at + l].copy_from_slice(&val[..l]);
                    }
                }
            }
        }
    }

    /// `Y = At M A` plus bias, residual and ReLU, into the block's `rows` output rows.
    fn output_transform(
        &self,
        m: &[f32],
        tiles: usize,
        rows: usize,
        residual: Option<&[f32]>,
        dst: &mut [f32],
    ) {
        let (w, cout) = (self.w, self.cout);
        let tw = w.div_ceil(2);
        for t in 0..tiles {
            let (ty, tx) = (t / tw, t % tw);
            for c0 in (0..cout).step_by(LANES) {
                let l = (cout - c0).min(LANES);
                let mut e = [[[0f32; LANES]; 4]; 4];
                for (p, ev) in e.iter_mut().flatten().enumerate() {
                    ev[..l].copy_from_slice(&m[(p * tiles + t) * cout + c0..][..l]);
                }
                // At M (2 x 4), then (At M) A (2 x 2).
                let mut a = [[[0f32; LANES]; 4]; 2];
                for j in 0..4 {
                    a[0][j] = add(&add(&e[0][j], &e[1][j]), &e[2][j]);
                    a[1][j] = sub(&sub(&e[1][j], &e[2][j]), &e[3][j]);
                }
                let y = [
                    [
                        add(&add(&a[0][0], &a[0][1]), &a[0][2]),
                        sub(&sub(&a[0][1], &a[0][2]), &a[0][3]),
                    ],
                    [
                        add(&add(&a[1][0], &a[1][1]), &a[1][2]),
                        sub(&sub(&a[1][1], &a[1][2]), &a[1][3]),
                    ],
                ];
                for (i, yr) in y.iter().enumerate() {
                    let oy = 2 * ty + i;
                    if oy >= rows {
                        continue;
                    }
                    for (j, yv) in yr.iter().enumerate() {
                        let ox = 2 * tx + j;
                        if ox >= w {
                            continue;
                        }
                        let at = (oy * w + ox) * cout + c0;
                        let o = &mut dst[at..at + l];
                        let bias = &self.bias[c0..c0 + l];
                        match residual {
                            Some(r) => {
                                for (((v, y), b), r) in
                                    o.iter_mut().zip(yv).zip(bias).zip(&r[at..at + l])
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

fn add(a: &Lanes, b: &Lanes) -> Lanes {
    std::array::from_fn(|q| a[q] + b[q])
}

fn sub(a: &Lanes, b: &Lanes) -> Lanes {
    std::array::from_fn(|q| a[q] - b[q])
}
