//! Our own f32 matrix product for AVX2, in the blocked layout of BLIS (Goto's algorithm): the
//! right operand packed in `KC x NC` blocks of `NR`-column slivers, the left in `MC x KC` blocks
//! of `MR`-row slivers, and a register-tile microkernel that keeps an `MR x NR` block of the
//! output in registers over `KC` steps of the reduction: `6 x 16`, 12 accumulators, two loads of
//! the right sliver and one broadcast per row each step, 15 of AVX2's 16 registers. The output
//! tile is prefetched when the kernel starts (it comes from L3 or memory; without the prefetch
//! the products ran at 55-66 GFLOP/s a core instead of 80-85, `time_gemm`).
//!
//! AVX-512 keeps the gemm crate's kernels: a `12 x 32` tile written the same way ran no faster
//! than them on an AMD EPYC (Zen 4), 2 threads (`time_gemm`, alternating in one process).
//!
//! The output is row-major (the vectors run along its rows, as every product of ours has it);
//! the operands take any strides, so a transpose is a swap of strides, resolved while packing.
//! A product split across threads gives each thread its own columns (where the left operand is
//! the smaller, so each packs all of it and its part of the right) or its own rows.

use std::cell::RefCell;

use rayon::prelude::*;

use super::base::SharedOut;
use super::isa::Isa;

/// The reduction block: the right sliver (`KC x NR`, 16 KB) stays in L1 across a block of rows.
const KC: usize = 256;
/// Rows of the left operand packed at once (a multiple of `MR`), kept in L2.
const MC: usize = 96;
/// Columns of the right operand packed at once (a multiple of `NR`).
const NC: usize = 2048;

/// The AVX2 tile's columns: the slivers of a pre-packed right operand ([`Rhs::Slivers`]) must
/// be this wide.
pub(crate) const NR: usize = 16;

/// Products of fewer output rows go to the gemm crate's kernels: ours packs the whole right
/// operand every call, which a few rows (the inference trunk's deep layers: 48 pixels against
/// 2304 x 256 weights at 96x128) do not repay.
pub(crate) const MIN_ROWS: usize = 64;

/// An operand: its first element, column stride and row stride (in floats).
#[derive(Clone, Copy)]
pub(crate) struct Operand {
    pub ptr: *const f32,
    pub cs: usize,
    pub rs: usize,
}

// SAFETY: read-only; the callers keep the memory alive and unchanged for the call.
unsafe impl Send for Operand {}
unsafe impl Sync for Operand {}

impl Operand {
    /// Element (row i, column j).
    #[inline(always)]
    unsafe fn at(&self, i: usize, j: usize) -> f32 {
        // SAFETY: the caller keeps (i, j) inside the operand.
        unsafe { *self.ptr.add(i * self.rs + j * self.cs) }
    }

    /// The same elements as the transpose's: (row j, column i) is this one's (i, j).
    fn transposed(&self) -> Operand {
        Operand {
            ptr: self.ptr,
            cs: self.rs,
            rs: self.cs,
        }
    }

    /// The operand from row `i`, column `j` on.
    fn offset(&self, i: usize, j: usize) -> Operand {
        Operand {
            ptr: self.ptr.wrapping_add(i * self.rs + j * self.cs),
            ..*self
        }
    }
}

/// The right operand: strided (packed per block by [`serial`]), or already in `NR`-column
/// slivers of all `k` steps each, sliver `s` at `ptr + s · k · NR`, zeros past the last column
/// ([`super::streamed::Panels`]: weights packed once at load, so a product of a few rows does not
/// pack them again every call).
#[derive(Clone, Copy)]
pub(crate) enum Rhs {
    Strided(Operand),
    Slivers { ptr: *const f32, k: usize },
}

// SAFETY: as Operand's.
unsafe impl Send for Rhs {}
unsafe impl Sync for Rhs {}

/// A microkernel: `c[MR x NR] (+)= a_sliver · b_sliver` over `kc` steps, `c` row-major with
/// rows `rs_c` apart.
type Kernel =
    unsafe fn(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rs_c: usize, add: bool);

/// The register tile of one instruction set.
#[derive(Clone, Copy)]
struct Tile {
    mr: usize,
    nr: usize,
    kernel: Kernel,
}

fn tile(isa: Isa) -> Option<Tile> {
    #[cfg(target_arch = "x86_64")]
    {
        match isa {
            Isa::Avx2 => Some(Tile {
                mr: 6,
                nr: NR,
                kernel: x86::kernel_6x16,
            }),
            Isa::Avx512 | Isa::Sse | Isa::Generic => None,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        None
    }
}

/// Whether [`sgemm`] runs at `isa` (else the caller uses the gemm crate's portable kernel).
pub(crate) fn supports(isa: Isa) -> bool {
    tile(isa).is_some()
}

/// `dst[m x n] (+)= lhs[m x k] · rhs[k x n]`, `dst` row-major with rows `dst_rs` apart (added to
/// when `read_dst`), on up to `threads` of rayon's threads.
///
/// # Safety
/// `isa` must be at most what the CPU has and [`supports`] it. `dst` must be valid for writes of
/// the `m x n` block (reads too when `read_dst`), and the operands for reads of every element
/// their strides reach; `dst` must not overlap them.
pub(crate) unsafe fn sgemm(
    isa: Isa,
    [m, n, k]: [usize; 3],
    (dst, dst_rs): (*mut f32, usize),
    read_dst: bool,
    lhs: Operand,
    rhs: Rhs,
    threads: usize,
) {
    let Some(t) = tile(isa) else {
        unreachable!("sgemm is called only where `supports` holds")
    };
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !read_dst {
            for i in 0..m {
                // SAFETY: row i of the block, inside dst as the caller promises.
                unsafe { std::ptr::write_bytes(dst.add(i * dst_rs), 0, n) };
            }
        }
        return;
    }
    let out = SharedOut(dst);
    // Where the left operand is the smaller (m <= n), each thread takes its own columns and packs
    // all of it; else its own rows, packing all of the right operand. (Rows sharing each packed
    // block of the right operand, packed by both threads, measured no faster: a 480x640 chunk
    // at AVX2 went from 0.66-0.92x PyTorch to 0.96-1.06x.)
    let by_columns = m <= n;
    let (len, unit) = if by_columns { (n, t.nr) } else { (m, t.mr) };
    let parts = threads.max(1).min(len.div_ceil(unit * 4)).max(1);
    if parts == 1 {
        // SAFETY: as the caller promises.
        unsafe { serial(t, [0, m], [0, n], k, out, dst_rs, read_dst, lhs, rhs) };
        return;
    }
    let per = len.div_ceil(parts).next_multiple_of(unit);
    (0..len.div_ceil(per)).into_par_iter().for_each(|p| {
        let (start, end) = (p * per, ((p + 1) * per).min(len));
        let (rows, cols) = if by_columns {
            ([0, m], [start, end])
        } else {
            ([start, end], [0, n])
        };
        // SAFETY: each part writes its own rows or columns of dst.
        unsafe { serial(t, rows, cols, k, out, dst_rs, read_dst, lhs, rhs) };
    });
}

thread_local! {
    static PACKED_A: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    static PACKED_B: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's buffer of `cell` (a fresh one if it is in use: a task stolen while
/// this thread waits).
fn with_buffer<R>(
    cell: &'static std::thread::LocalKey<RefCell<Vec<f32>>>,
    f: impl FnOnce(&mut Vec<f32>) -> R,
) -> R {
    cell.with(|c| match c.try_borrow_mut() {
        Ok(mut b) => f(&mut b),
        Err(_) => f(&mut Vec::new()),
    })
}

/// Rows `rows` and columns `cols` of the product on this thread: each `KC x NC` block of the
/// right operand packed, then the rows in `MC x KC` blocks of the left, then the tiles.
#[allow(clippy::too_many_arguments)]
unsafe fn serial(
    t: Tile,
    [m0, m1]: [usize; 2],
    [n0, n1]: [usize; 2],
    k: usize,
    dst: SharedOut,
    dst_rs: usize,
    read_dst: bool,
    lhs: Operand,
    rhs: Rhs,
) {
    with_buffer(&PACKED_B, |b| {
        with_buffer(&PACKED_A, |a_buf| {
            let mut tile_buf = [0f32; 6 * 16];
            for jc in (n0..n1).step_by(NC) {
                let nc = NC.min(n1 - jc);
                for pc in (0..k).step_by(KC) {
                    let kc = KC.min(k - pc);
                    // A later block of the reduction adds to what the earlier ones wrote.
                    let add = read_dst || pc > 0;
                    // The block's slivers: where they start, and how far apart.
                    let (b_block, b_stride) = match rhs {
                        Rhs::Strided(op) => {
                            // SAFETY: rows pc..pc+kc and columns jc..jc+nc are inside rhs.
                            unsafe { pack(b, op.offset(pc, jc), kc, nc, t.nr) };
                            (b.as_ptr(), kc * t.nr)
                        }
                        // Columns from jc (a multiple of NR: the threads' and the blocks'
                        // splits are), steps from pc, in slivers of all k steps.
                        Rhs::Slivers { ptr, k } => (
                            ptr.wrapping_add((jc / t.nr) * k * t.nr + pc * t.nr),
                            k * t.nr,
                        ),
                    };
                    for ic in (m0..m1).step_by(MC) {
                        let mc = MC.min(m1 - ic);
                        // SAFETY: rows ic..ic+mc and columns pc..pc+kc are inside lhs.
                        unsafe { pack(a_buf, lhs.offset(ic, pc).transposed(), kc, mc, t.mr) };
                        for jr in 0..nc.div_ceil(t.nr) {
                            let nr = t.nr.min(nc - jr * t.nr);
                            let bs = b_block.wrapping_add(jr * b_stride);
                            for ir in 0..mc.div_ceil(t.mr) {
                                let mr = t.mr.min(mc - ir * t.mr);
                                let a = a_buf[ir * kc * t.mr..].as_ptr();
                                // SAFETY: (row ic + ir·MR, column jc + jr·NR) starts a tile of
                                // the block the caller gave this thread.
                                let c = unsafe {
                                    dst.0.add((ic + ir * t.mr) * dst_rs + jc + jr * t.nr)
                                };
                                if mr == t.mr && nr == t.nr {
                                    // SAFETY: a whole tile inside dst; the slivers hold kc
                                    // steps.
                                    unsafe { (t.kernel)(kc, a, bs, c, dst_rs, add) };
                                    continue;
                                }
                                // A partial tile: computed whole into the buffer (the packed
                                // slivers are zero-padded), then its valid part stored.
                                // SAFETY: the buffer holds MR x NR floats, rows NR apart.
                                unsafe {
                                    (t.kernel)(kc, a, bs, tile_buf.as_mut_ptr(), t.nr, false)
                                };
                                // SAFETY: the tile's valid part is inside dst.
                                unsafe { store_partial(&tile_buf, t.nr, [mr, nr], c, dst_rs, add) };
                            }
                        }
                    }
                }
            }
        })
    });
}

/// The valid `mr x nr` part of a tile computed into `tile` (rows `stride` apart) stored at `c`
/// (rows `dst_rs` apart), added to what is there when `add`.
///
/// # Safety
/// `c` must be valid for reads and writes of that `mr x nr` block.
unsafe fn store_partial(
    tile: &[f32],
    stride: usize,
    [mr, nr]: [usize; 2],
    c: *mut f32,
    dst_rs: usize,
    add: bool,
) {
    for i in 0..mr {
        for j in 0..nr {
            // SAFETY: (i, j) is inside the block, as the caller promises.
            unsafe {
                let d = c.add(i * dst_rs + j);
                let v = tile[i * stride + j];
                *d = if add { *d + v } else { v };
            }
        }
    }
}

/// Floats past a packed buffer's slivers that the AVX2 packers may write (a 6-float sliver's
/// last step is stored 8 floats wide).
const SLACK: usize = 8;

/// Makes `buf` hold at least `len + SLACK` floats. The packers write every one of the first
/// `len` (zeros past the operand's edge), so nothing is cleared.
fn reserve(buf: &mut Vec<f32>, len: usize) {
    if buf.len() < len + SLACK {
        buf.resize(len + SLACK, 0.0);
    }
}

/// `op[kc x n]` into `w`-column slivers, each `kc` steps of `w` floats (zeros past `n`): the
/// right operand's `NR`-column slivers, and the left operand's `MR`-row ones from its
/// transpose ([`Operand::transposed`]).
///
/// # Safety
/// The CPU runs AVX2 (sgemm runs only there); rows `0..kc` and columns `0..n` are inside `op`.
unsafe fn pack(buf: &mut Vec<f32>, op: Operand, kc: usize, n: usize, w: usize) {
    let slivers = n.div_ceil(w);
    reserve(buf, slivers * kc * w);
    for s in 0..slivers {
        let (j0, width) = (s * w, w.min(n - s * w));
        let out = buf[s * kc * w..].as_mut_ptr();
        let whole_runs = op.cs == 1 && width == w;
        // SAFETY: the sliver's kc x w floats (and SLACK past them) are inside buf; its columns
        // j0..j0+width inside op, as the caller promises.
        unsafe {
            match (w, whole_runs, op.rs == 1) {
                // Each step's floats are one run (a row-major right operand, the transpose of a
                // column-major left one): copied at a fixed size.
                (16, true, _) => copy_runs::<16>(out, op.ptr.add(j0), op.rs, kc),
                (6, true, _) => copy_runs::<6>(out, op.ptr.add(j0), op.rs, kc),
                // Each column is one run (`Wᵀ` on the right, a row-major left operand): 8 x 8
                // transposes of the columns' runs.
                #[cfg(target_arch = "x86_64")]
                (16, _, true) => {
                    x86::pack_transposed::<16>(out, op.ptr.add(j0 * op.cs), op.cs, width, kc)
                }
                #[cfg(target_arch = "x86_64")]
                (6, _, true) => {
                    x86::pack_transposed::<6>(out, op.ptr.add(j0 * op.cs), op.cs, width, kc)
                }
                _ => {
                    for p in 0..kc {
                        for j in 0..w {
                            let v = if j < width { op.at(p, j0 + j) } else { 0.0 };
                            *out.add(p * w + j) = v;
                        }
                    }
                }
            }
        }
    }
}

/// `kc` runs of `W` floats, `stride` apart from `src`, one after the other at `out`.
///
/// # Safety
/// The runs are readable and `out` is writable for `kc · W` floats.
unsafe fn copy_runs<const W: usize>(out: *mut f32, src: *const f32, stride: usize, kc: usize) {
    for p in 0..kc {
        // SAFETY: as the caller promises.
        unsafe { std::ptr::copy_nonoverlapping(src.add(p * stride), out.add(p * W), W) };
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::super::base::x86::transpose8;

    /// A sliver of `W` floats a step from `lines` runs of `kc` floats (run `l` at
    /// `src + l · stride`; `lines <= W`, the rest zeros): `out[p · W + l] = src[l · stride + p]`,
    /// by 8 x 8 transposes in registers. With `W = 6` each step is stored 8 floats wide (the
    /// next step's store overwrites the 2 extra, the last step's land in the buffer's slack).
    ///
    /// # Safety
    /// The CPU runs AVX2; the runs are readable for `kc` floats; `out` is writable for `kc · W`
    /// floats and 8 more.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pack_transposed<const W: usize>(
        out: *mut f32,
        src: *const f32,
        stride: usize,
        lines: usize,
        kc: usize,
    ) {
        // SAFETY (whole body): reads inside the runs, writes inside out, as promised.
        unsafe {
            for half in 0..W.div_ceil(8) {
                let l0 = half * 8;
                let mut p = 0;
                while p + 8 <= kc {
                    let r: [__m256; 8] = std::array::from_fn(|l| {
                        if l0 + l < lines {
                            _mm256_loadu_ps(src.add((l0 + l) * stride + p))
                        } else {
                            _mm256_setzero_ps()
                        }
                    });
                    let c = transpose8(r);
                    for (q, v) in c.iter().enumerate() {
                        _mm256_storeu_ps(out.add((p + q) * W + l0), *v);
                    }
                    p += 8;
                }
                for p in p..kc {
                    for l in l0..(l0 + 8).min(W) {
                        *out.add(p * W + l) = if l < lines {
                            *src.add(l * stride + p)
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }

    /// The AVX2 tile: 6 rows x 16 columns in 12 registers.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn kernel_6x16(
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rs_c: usize,
        add: bool,
    ) {
        const MR: usize = 6;
        let mut acc = [[_mm256_setzero_ps(); 2]; MR];
        // SAFETY (whole body): the slivers hold kc steps of MR and 16 floats; c a 6 x 16 tile.
        unsafe {
            // The output tile comes from far caches or memory: asked for now, it is there when
            // the sums are done.
            for i in 0..MR {
                _mm_prefetch::<_MM_HINT_T0>(c.add(i * rs_c).cast());
                _mm_prefetch::<_MM_HINT_T0>(c.add(i * rs_c + 15).cast());
            }
            let mut step = |p: usize| {
                let b0 = _mm256_loadu_ps(b.add(p * 16));
                let b1 = _mm256_loadu_ps(b.add(p * 16 + 8));
                let ap = a.add(p * MR);
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai = _mm256_broadcast_ss(&*ap.add(i));
                    row[0] = _mm256_fmadd_ps(ai, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(ai, b1, row[1]);
                }
            };
            // Four steps a loop: the loop's own instructions are a fifth of a step's.
            let mut p = 0;
            while p + 4 <= kc {
                step(p);
                step(p + 1);
                step(p + 2);
                step(p + 3);
                p += 4;
            }
            while p < kc {
                step(p);
                p += 1;
            }
            for (i, row) in acc.iter().enumerate() {
                let ci = c.add(i * rs_c);
                for (h, v) in row.iter().enumerate() {
                    let v = if add {
                        _mm256_add_ps(_mm256_loadu_ps(ci.add(8 * h)), *v)
                    } else {
                        *v
                    };
                    _mm256_storeu_ps(ci.add(8 * h), v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a plain triple loop in f64, for every instruction set this CPU runs, on shapes
    /// with partial tiles, several reduction and column blocks, both operand layouts, both
    /// splits across threads and `read_dst`.
    #[test]
    fn matches_a_plain_product() {
        let isas: Vec<Isa> = [Isa::Avx2]
            .into_iter()
            .filter(|i| *i <= super::super::isa::detected() && supports(*i))
            .collect();
        for isa in isas {
            for [m, n, k] in [
                [1, 1, 1],
                [7, 17, 3],
                [13, 33, 300],
                [100, 40, 513],
                [40, 2100, 70],
                [97, 65, 0],
            ] {
                for (transpose_a, transpose_b) in [(false, false), (true, false), (false, true)] {
                    for read_dst in [false, true] {
                        for threads in [1, 2] {
                            check(isa, [m, n, k], transpose_a, transpose_b, read_dst, threads);
                        }
                    }
                }
            }
        }
    }

    /// The same bits on one thread or two, whichever way the product is split: each output's
    /// reduction runs in the same order on any thread.
    #[test]
    fn threads_do_not_change_the_bits() {
        if super::super::isa::detected() < Isa::Avx2 {
            return;
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for [m, n, k] in [
            [816, 512, 3200],
            [512, 3200, 816],
            [102, 102, 64],
            [300, 40, 513],
        ] {
            // Values that round (unlike `operands`' exact ones, whose sums are exact in any
            // order), so that a changed reduction order would change the bits.
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.61).cos()).collect();
            let run = |threads: usize| {
                let mut dst = vec![0f32; m * n];
                let lhs = Operand {
                    ptr: a.as_ptr(),
                    cs: 1,
                    rs: k,
                };
                let rhs = Operand {
                    ptr: b.as_ptr(),
                    cs: 1,
                    rs: n,
                };
                // SAFETY: dst holds m x n floats; the operands are m x k and k x n row-major.
                pool.install(|| unsafe {
                    sgemm(
                        Isa::Avx2,
                        [m, n, k],
                        (dst.as_mut_ptr(), n),
                        false,
                        lhs,
                        Rhs::Strided(rhs),
                        threads,
                    )
                });
                dst
            };
            assert!(run(1) == run(2), "{m}x{n}x{k}: one thread and two differ");
        }
    }

    /// Weights packed once in slivers ([`Rhs::Slivers`], from [`Panels`]) give the bits the
    /// strided operand, packed per call, gives: the same kernel over the same blocks. Shapes
    /// with a partial last sliver, several reduction blocks and both splits across threads.
    #[test]
    fn slivers_give_the_strided_bits() {
        use super::super::streamed::Panels;
        if super::super::isa::detected() < Isa::Avx2 {
            return;
        }
        for ([m, n, k], threads) in [
            ([16, 256, 2304], 2),
            ([48, 128, 1152], 1),
            ([100, 3200, 512], 2),
            ([300, 40, 513], 2),
            ([7, 33, 600], 1),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.61).cos()).collect();
            let panels = Panels::new(&b, k, n);
            let lhs = Operand {
                ptr: a.as_ptr(),
                cs: 1,
                rs: k,
            };
            let run = |rhs: Rhs| {
                let mut dst = vec![0f32; m * n];
                // SAFETY: dst holds m x n floats; lhs is m x k row-major, rhs k x n (strided
                // row-major, or its slivers).
                unsafe {
                    sgemm(
                        Isa::Avx2,
                        [m, n, k],
                        (dst.as_mut_ptr(), n),
                        false,
                        lhs,
                        rhs,
                        threads,
                    )
                };
                dst
            };
            let strided = run(Rhs::Strided(Operand {
                ptr: b.as_ptr(),
                cs: 1,
                rs: n,
            }));
            let slivers = run(Rhs::Slivers {
                ptr: panels.slivers().0.as_ptr(),
                k,
            });
            assert!(
                strided == slivers,
                "{m}x{n}x{k}: slivers and strided differ"
            );
        }
    }

    /// An `m x k` and a `k x n` operand of small exact values.
    fn operands([m, n, k]: [usize; 3]) -> (Vec<f32>, Vec<f32>) {
        let a = (0..m * k)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 64.0)
            .collect();
        let b = (0..k * n)
            .map(|i| ((i * 53 % 89) as f32 - 44.0) / 32.0)
            .collect();
        (a, b)
    }

    fn check(isa: Isa, [m, n, k]: [usize; 3], ta: bool, tb: bool, read: bool, threads: usize) {
        let (a, b) = operands([m, n, k]);
        // Row-major, or column-major (its transpose stored row-major).
        let operand = |v: &[f32], rows: usize, cols: usize, transposed: bool| {
            let (cs, rs) = if transposed { (rows, 1) } else { (1, cols) };
            Operand {
                ptr: v.as_ptr(),
                cs,
                rs,
            }
        };
        let (lhs, rhs) = (operand(&a, m, k, ta), operand(&b, k, n, tb));
        // dst rows 3 floats wider than n: the gap must stay untouched.
        let rs = n + 3;
        let mut dst: Vec<f32> = (0..m * rs).map(|i| (i % 7) as f32).collect();
        let before = dst.clone();
        // SAFETY: dst holds m rows of rs >= n floats; the operands cover their strides.
        unsafe {
            sgemm(
                isa,
                [m, n, k],
                (dst.as_mut_ptr(), rs),
                read,
                lhs,
                Rhs::Strided(rhs),
                threads,
            )
        };
        for i in 0..m {
            for j in 0..rs {
                let got = dst[i * rs + j];
                if j >= n {
                    assert_eq!(got, before[i * rs + j], "{isa} gap touched");
                    continue;
                }
                let mut want = if read { before[i * rs + j] as f64 } else { 0.0 };
                for p in 0..k {
                    // SAFETY: inside the operands.
                    want += unsafe { lhs.at(i, p) as f64 * rhs.at(p, j) as f64 };
                }
                let tol = 1e-5 * (1.0 + want.abs()) * (k as f64).sqrt().max(1.0);
                assert!(
                    (got as f64 - want).abs() <= tol,
                    "{isa} {m}x{n}x{k} ta {ta} tb {tb} read {read} threads {threads} at ({i},{j}): {got} vs {want}"
                );
            }
        }
    }
}
