//! The weight gradient of the trunk's 3x3 stride-1 convolutions by Winograd's transforms
//! ([`super::winograd`]), where im2col spends `9` multiplies per output pixel and channel pair
//! and this spends `N² / M²`: 2.25 at F(4x4, 3x3), 4 at F(2x2, 3x3).
//!
//! A tile's output is linear in the weights, `Y = At [(G g Gt) ⊙ (Bt d B)] A`, so its share of
//! the weight gradient is that map's transpose applied to the output gradient:
//! `dg = Gt [(A dY At) ⊙ (Bt d B)] G`. Summed over the tiles of a batch, the `⊙` becomes one
//! product per point of the transformed tile, `S_p[cout, cin] = Σ_t D_p[t, cout]ᵀ · V_p[t, cin]`
//! (a reduction over the tiles), and `Gt S G` per channel pair gives the 3x3 gradient.
//!
//! The sums run in a fixed order whatever the threads do (runs of images one after the other,
//! each point's product on one thread over the run's tiles in order), so a step gives the same
//! bits every time.

use std::marker::PhantomData;

use rayon::prelude::*;

use super::gemm::gemm_slice;
use super::winograd::{
    F2, F4, Input, LANES, Tile, TileOp, TileRow, Transform, Wide, load, wide, with_scratch,
};

/// The floats of a block's transformed tiles (4 MiB), or twice the sums where those are larger
/// (each block reads and writes all of them once). Layer1's weight gradient at batch 8 and
/// 480x640 (64 channels, 120x160) at AVX2 took 41 ms in blocks of this size, 59 ms in blocks of
/// 1 MiB and 50-52 ms in blocks of 16 MiB or a whole image; the deeper layers, whose floor is
/// their sums, moved by less than the noise. The unit tests use a small bound, so that they see
/// several blocks.
#[cfg(not(test))]
const BLOCK_FLOATS: usize = 1024 * 1024;
#[cfg(test)]
const BLOCK_FLOATS: usize = 16 * 1024;

/// The weight gradient of one convolution (`cin` to `cout` channels) summed over runs of images.
pub struct WeightGrad {
    tile: Tile,
    cin: usize,
    cout: usize,
    /// `S_p` per point, `[N²][cout][cin]`.
    sums: Vec<f32>,
    /// Whether a run has written the sums (the first one writes them, the later add).
    started: bool,
}

impl WeightGrad {
    pub fn new(cin: usize, cout: usize, tile: Tile) -> Self {
        assert!(
            super::winograd::supports(cin, cout),
            "winograd: channels not multiples of {LANES}"
        );
        let points = tile.points();
        Self {
            tile,
            cin,
            cout,
            sums: vec![0f32; points * cout * cin],
            started: false,
        }
    }

    /// The floats of one block of transformed tiles: [`BLOCK_FLOATS`], or twice the sums.
    fn block_floats(&self) -> usize {
        BLOCK_FLOATS.max(2 * self.sums.len())
    }

    /// How many `h x w` images a run of [`WeightGrad::add`] should take (the caller's NHWC
    /// copies are a run's size): enough to fill a block, at least one.
    pub fn images_per_run(&self, h: usize, w: usize) -> usize {
        let m = self.tile.m();
        let per_image = h.div_ceil(m) * w.div_ceil(m) * self.tile.points() * (self.cin + self.cout);
        (self.block_floats() / per_image.max(1)).max(1)
    }

    /// Adds the products of `images` NHWC images: their inputs `x` (`images x h x w x cin`)
    /// and the gradients of their outputs `dy` (`images x h x w x cout`, the same size: stride
    /// 1, padding 1). The slices must have those sizes (a caller's bug otherwise: it panics).
    pub fn add(&mut self, x: &[f32], dy: &[f32], images: usize, h: usize, w: usize) {
        assert_eq!(
            x.len(),
            images * h * w * self.cin,
            "winograd grad: input size"
        );
        assert_eq!(
            dy.len(),
            images * h * w * self.cout,
            "winograd grad: gradient size"
        );
        match self.tile {
            Tile::F2 => self.add_tiles::<2, 4, F2>(x, dy, [images, h, w]),
            Tile::F4 => self.add_tiles::<4, 6, F4>(x, dy, [images, h, w]),
        }
        self.started = true;
    }

    /// The run's tiles in blocks of tile rows, each transformed in parallel by tile rows into
    /// `v` (`[tiles][N²][cin]`) and `d` (`[tiles][N²][cout]`), then one single-threaded product
    /// per point, in parallel over the points, into its sums.
    fn add_tiles<const M: usize, const N: usize, T: Transform<M, N>>(
        &mut self,
        x: &[f32],
        dy: &[f32],
        [images, h, w]: [usize; 3],
    ) {
        let (cin, cout) = (self.cin, self.cout);
        let points = N * N;
        let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
        let per_row = tw * points * (cin + cout);
        // Blocks of whole tile rows (counted over the run's images), one after the other.
        let rows = (self.block_floats() / per_row).clamp(1, images * th);
        let zeros = vec![0f32; cin.max(cout)];
        for r0 in (0..images * th).step_by(rows) {
            let r1 = (r0 + rows).min(images * th);
            let accumulate = self.started || r0 > 0;
            let sums = &mut self.sums;
            let tiles = (r1 - r0) * tw;
            with_scratch(tiles * points * (cin + cout), |scratch| {
                let (v, d) = scratch.split_at_mut(tiles * points * cin);
                v.par_chunks_mut(tw * points * cin)
                    .zip(d.par_chunks_mut(tw * points * cout))
                    .enumerate()
                    .for_each(|(r, (vr, dr))| {
                        let at = [(r0 + r) / th, (r0 + r) % th];
                        wide(TileRow::<M, N, T, Input> {
                            src: x,
                            zeros: &zeros[..cin],
                            dims: [h, w, cin],
                            at,
                            row: vr,
                            op: PhantomData,
                        });
                        wide(TileRow::<M, N, T, OutputGrad> {
                            src: dy,
                            zeros: &zeros[..cout],
                            dims: [h, w, cout],
                            at,
                            row: dr,
                            op: PhantomData,
                        });
                    });
                let (v, d) = (&*v, &*d);
                sums.par_chunks_mut(cout * cin)
                    .enumerate()
                    .for_each(|(p, s)| {
                        // S_p[cout, cin] (+)= D_p^T[cout, tiles] · V_p[tiles, cin]
                        gemm_slice(
                            [cout, cin, tiles],
                            (s, cin, accumulate),
                            (&d[p * cout..], points * cout, 1),
                            (&v[p * cin..], 1, points * cin),
                            false,
                        );
                    });
            });
        }
    }

    /// The gradient, `[cout][cin][3][3]` (zeros if no run was added).
    pub fn finish(self) -> Vec<f32> {
        match self.tile {
            Tile::F2 => self.finish_tiles::<2, 4, F2>(),
            Tile::F4 => self.finish_tiles::<4, 6, F4>(),
        }
    }

    /// `Gt S G` for every channel pair, in parallel over the output channels, [`LANES`] input
    /// channels at a time.
    fn finish_tiles<const M: usize, const N: usize, T: Transform<M, N>>(self) -> Vec<f32> {
        let (cin, cout) = (self.cin, self.cout);
        let mut dw = vec![0f32; cout * cin * 9];
        if !self.started {
            return dw;
        }
        let sums = &self.sums;
        dw.par_chunks_mut(cin * 9)
            .enumerate()
            .for_each(|(co, out)| {
                wide(Taps::<M, N, T> {
                    sums,
                    co,
                    cout,
                    out,
                    transform: PhantomData,
                })
            });
        dw
    }
}

/// The output gradient's transform, `A dY At` ([`grad_tile`]).
struct OutputGrad;

impl<const M: usize, const N: usize, T: Transform<M, N>> TileOp<M, N, T> for OutputGrad {
    #[inline(always)]
    fn tile(src: &[f32], zeros: &[f32], dims: [usize; 3], at: [usize; 3], out: &mut [f32]) {
        grad_tile::<M, N, T>(src, zeros, dims, at, out)
    }
}

/// `Gt S G` for output channel `co` and every input channel into `out` (`[cin][3][3]`), from
/// the sums `[N²][cout][cin]`, [`LANES`] input channels at a time.
struct Taps<'a, const M: usize, const N: usize, T> {
    sums: &'a [f32],
    co: usize,
    cout: usize,
    out: &'a mut [f32],
    transform: PhantomData<T>,
}

impl<const M: usize, const N: usize, T: Transform<M, N>> Wide for Taps<'_, M, N, T> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        let (co, cout, cin) = (self.co, self.cout, self.out.len() / 9);
        for c0 in (0..cin).step_by(LANES) {
            // Rows: each point row i onto the 3 taps across, then each tap column down.
            let mut r = [[[0f32; LANES]; 3]; N];
            for (i, ri) in r.iter_mut().enumerate() {
                let mut row = [[0f32; LANES]; N];
                for (j, v) in row.iter_mut().enumerate() {
                    *v = load(self.sums, ((i * N + j) * cout + co) * cin + c0);
                }
                *ri = T::weight_t(&row);
            }
            for kx in 0..3 {
                let mut col = [[0f32; LANES]; N];
                for (v, ri) in col.iter_mut().zip(&r) {
                    *v = ri[kx];
                }
                for (ky, taps) in T::weight_t(&col).iter().enumerate() {
                    for (q, t) in taps.iter().enumerate() {
                        self.out[(c0 + q) * 9 + ky * 3 + kx] = *t;
                    }
                }
            }
        }
    }
}

/// `A dY At` for output tile `(ty, tx)` of image `img` of the NHWC gradients `dy` (`h x w x
/// cout` each) into `dt` (`[N²][cout]`): the `M x M` block (zeros past the map's edge, where
/// the tile overhangs it) onto the `N x N` points, rows first, then columns.
#[inline(always)]
fn grad_tile<const M: usize, const N: usize, T: Transform<M, N>>(
    dy: &[f32],
    zeros: &[f32],
    [h, w, cout]: [usize; 3],
    [img, ty, tx]: [usize; 3],
    dt: &mut [f32],
) {
    let mut g = [[zeros; M]; M];
    for (a, ga) in g.iter_mut().enumerate() {
        let y = M * ty + a;
        for (b, gb) in ga.iter_mut().enumerate() {
            let xx = M * tx + b;
            if y < h && xx < w {
                *gb = &dy[((img * h + y) * w + xx) * cout..][..cout];
            }
        }
    }
    // Plain loops into arrays, as in `input_tile`.
    let mut r = [[[0f32; LANES]; N]; M];
    for c0 in (0..cout).step_by(LANES) {
        for (ri, ga) in r.iter_mut().zip(&g) {
            let mut row = [[0f32; LANES]; M];
            for (v, gb) in row.iter_mut().zip(ga) {
                *v = load(gb, c0);
            }
            *ri = T::output_t(&row);
        }
        for k in 0..N {
            let mut col = [[0f32; LANES]; M];
            for (v, ri) in col.iter_mut().zip(&r) {
                *v = ri[k];
            }
            for (i, c) in T::output_t(&col).iter().enumerate() {
                dt[(i * N + k) * cout + c0..][..LANES].copy_from_slice(c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct weight gradient: `dW[co][ci][ky][kx] = Σ dy[n][y][x][co] · x[n][y+ky-1][x+kx-1][ci]`.
    fn direct(x: &[f32], dy: &[f32], [n, h, w, cin, cout]: [usize; 5]) -> Vec<f32> {
        let mut dw = vec![0f64; cout * cin * 9];
        for b in 0..n {
            for y in 0..h {
                for xx in 0..w {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (sy, sx) = (y + ky, xx + kx);
                            if sy < 1 || sx < 1 || sy > h || sx > w {
                                continue;
                            }
                            let xi = ((b * h + sy - 1) * w + sx - 1) * cin;
                            let gi = ((b * h + y) * w + xx) * cout;
                            for co in 0..cout {
                                for ci in 0..cin {
                                    dw[(co * cin + ci) * 9 + ky * 3 + kx] +=
                                        dy[gi + co] as f64 * x[xi + ci] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        dw.into_iter().map(|v| v as f32).collect()
    }

    /// Both tile sizes against the direct sum: maps that are not multiples of the tile (the
    /// tiles overhang the bottom and right edges), several images a run (each image's last
    /// tile row reads the next image's rows as padding), and runs added one after another.
    #[test]
    fn matches_the_direct_weight_gradient() {
        for (tile, [n, h, w, cin, cout]) in [
            (Tile::F4, [3, 17, 19, 16, 32]),
            (Tile::F2, [2, 9, 11, 32, 16]),
            (Tile::F4, [6, 5, 6, 16, 16]),
            (Tile::F4, [1, 8, 8, 16, 16]),
        ] {
            let x: Vec<f32> = (0..n * h * w * cin)
                .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
                .collect();
            let dy: Vec<f32> = (0..n * h * w * cout)
                .map(|i| ((i * 104_729 % 777) as f32 / 388.5) - 1.0)
                .collect();
            let want = direct(&x, &dy, [n, h, w, cin, cout]);
            let mut wg = WeightGrad::new(cin, cout, tile);
            let per = wg.images_per_run(h, w).min(n);
            assert!(
                per < n || n == 1,
                "{tile:?}: the test should see several runs"
            );
            let (img_x, img_g) = (h * w * cin, h * w * cout);
            for at in (0..n).step_by(per) {
                let k = per.min(n - at);
                wg.add(
                    &x[at * img_x..(at + k) * img_x],
                    &dy[at * img_g..(at + k) * img_g],
                    k,
                    h,
                    w,
                );
            }
            let got = wg.finish();
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (a - b).abs() <= 2e-5 * scale,
                    "{tile:?} {n}x{h}x{w} {cin}->{cout} [{i}]: {a} vs {b} (scale {scale})"
                );
            }
        }
    }
}
