//! Where a training step or a chunk spends its time, by op group: wall-clock timers around the
//! CPU kernels' entry points, the floating-point work each did, and the time spent in the
//! allocator. `act-train bench --profile` and `act-infer bench --profile` turn them into a table
//! (docs/cpu-kernels.md); off, each timer is one relaxed atomic load.
//!
//! The network runs one op at a time (the autodiff graph and the forward are sequential; each op
//! is parallel inside), so the ops' wall times add up to the step's, and what the timers do not
//! cover is burn's own ops: elementwise arithmetic, reshapes, and the autodiff bookkeeping. A
//! timer inside another on the same thread counts nothing (the outer one holds the time).
//!
//! FLOPs follow torch's FlopCounter, so they compare with its count of LeRobot's step: 2·m·n·k a
//! matrix product, a convolution as its direct form (2 · outputs · Cin · kh · kw, also under
//! Winograd), backward products as their forward ones; softmax, layer norm and dropout as 0.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use serde::Serialize;

/// An op group of the profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    /// The backbone's convolutions, with their frozen batch norm, residual and ReLU.
    Convolution,
    /// The attention's query, key, value and output projections.
    AttentionProjection,
    /// The feed-forward blocks' two linears (and their ReLU).
    FeedForward,
    /// Every other linear: the input projections, the VAE's heads, the action head.
    OtherLinear,
    /// The attention's two products per head (scores and context), with their dropout.
    Attention,
    /// The softmax of the scores (its share of the attention kernel's thread time).
    Softmax,
    /// Layer norms.
    LayerNorm,
    /// Dropout on activations (the attention weights' dropout is in [`Group::Attention`]).
    Dropout,
    /// Time in malloc, realloc and free, summed over the threads and divided by their count; it
    /// overlaps the groups that allocate.
    Allocator,
}

impl Group {
    /// Every group, in the profile's order.
    pub const ALL: [Group; 9] = [
        Group::Convolution,
        Group::AttentionProjection,
        Group::FeedForward,
        Group::OtherLinear,
        Group::Attention,
        Group::Softmax,
        Group::LayerNorm,
        Group::Dropout,
        Group::Allocator,
    ];

    /// The name the table prints.
    pub fn label(self) -> &'static str {
        match self {
            Group::Convolution => "convolutions",
            Group::AttentionProjection => "attention projections",
            Group::FeedForward => "feed-forward",
            Group::OtherLinear => "other linears",
            Group::Attention => "attention products",
            Group::Softmax => "softmax",
            Group::LayerNorm => "layer norm",
            Group::Dropout => "dropout",
            Group::Allocator => "allocator (overlaps)",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

struct Totals {
    ns: AtomicU64,
    flop: AtomicU64,
    calls: AtomicU64,
}

#[allow(clippy::declare_interior_mutable_const)]
const ZERO: Totals = Totals {
    ns: AtomicU64::new(0),
    flop: AtomicU64::new(0),
    calls: AtomicU64::new(0),
};

static ENABLED: AtomicBool = AtomicBool::new(false);
static TOTALS: [Totals; Group::ALL.len()] = [ZERO; Group::ALL.len()];

thread_local! {
    static DEPTH: Cell<u32> = const { Cell::new(0) };
    static LABEL: Cell<Option<Group>> = const { Cell::new(None) };
}

/// Turns the timers on or off (off by default).
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Whether the timers are on.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

fn add(group: Group, ns: u64, flop: u64, calls: u64) {
    let t = &TOTALS[group.index()];
    t.ns.fetch_add(ns, Ordering::Relaxed);
    t.flop.fetch_add(flop, Ordering::Relaxed);
    t.calls.fetch_add(calls, Ordering::Relaxed);
}

/// A running timer of one op; it adds its time to its group when dropped.
pub struct Span {
    group: Group,
    flop: u64,
    start: Instant,
    /// A share of the time given to another group (the softmax's inside the attention).
    split: Option<(Group, f64)>,
}

/// Times the op that runs until the returned span drops, with `flop` floating-point operations;
/// `None` when the timers are off or another span of this thread is running.
pub fn span(group: Group, flop: u64) -> Option<Span> {
    if !enabled() || DEPTH.get() > 0 {
        return None;
    }
    DEPTH.set(1);
    Some(Span {
        group,
        flop,
        start: Instant::now(),
        split: None,
    })
}

impl Span {
    /// Gives `fraction` of this span's time to `group` (with no FLOPs).
    pub fn split_off(&mut self, group: Group, fraction: f64) {
        self.split = Some((group, fraction.clamp(0.0, 1.0)));
    }
}

impl Drop for Span {
    fn drop(&mut self) {
        let ns = self.start.elapsed().as_nanos() as u64;
        let moved = self.split.map_or(0, |(g, f)| {
            let moved = (ns as f64 * f) as u64;
            add(g, moved, 0, 0);
            moved
        });
        add(self.group, ns - moved, self.flop, 1);
        DEPTH.set(0);
    }
}

/// Runs `f` with the linears it calls (forward, and their backward later) counted as `group`.
pub fn labelled<R>(group: Group, f: impl FnOnce() -> R) -> R {
    let before = LABEL.replace(Some(group));
    let r = f();
    LABEL.set(before);
    r
}

/// The group a linear called now belongs to.
pub fn linear_group() -> Group {
    LABEL.get().unwrap_or(Group::OtherLinear)
}

/// Thread time of a part of a parallel kernel, for [`Span::split_off`].
pub fn thread_clock() -> Option<Instant> {
    enabled().then(Instant::now)
}

/// A parallel kernel's thread time and the thread time of one part of it (the softmax inside
/// the attention), for [`Span::split_off`].
#[derive(Default)]
pub struct PartClock {
    task_ns: AtomicU64,
    part_ns: AtomicU64,
}

impl PartClock {
    /// A task that began at `start` ([`thread_clock`]) ends.
    pub fn task(&self, start: Option<Instant>) {
        if let Some(t) = start {
            self.task_ns
                .fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        }
    }

    /// The part that began at `start` ends.
    pub fn part(&self, start: Option<Instant>) {
        if let Some(t) = start {
            self.part_ns
                .fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        }
    }

    /// The part's share of the tasks' time.
    pub fn fraction(&self) -> f64 {
        let task = self.task_ns.load(Ordering::Relaxed);
        if task == 0 {
            return 0.0;
        }
        self.part_ns.load(Ordering::Relaxed) as f64 / task as f64
    }
}

/// One group's totals.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct GroupTotals {
    pub ms: f64,
    pub flop: f64,
    pub calls: u64,
}

/// Every group's totals at one moment, in [`Group::ALL`]'s order.
#[derive(Debug, Clone, Copy, Default)]
pub struct Snapshot(pub [GroupTotals; Group::ALL.len()]);

/// The totals so far.
pub fn snapshot() -> Snapshot {
    let threads = rayon::current_num_threads().max(1) as f64;
    Snapshot(Group::ALL.map(|g| {
        let t = &TOTALS[g.index()];
        let ms = t.ns.load(Ordering::Relaxed) as f64 / 1e6;
        GroupTotals {
            // The allocator's time is summed over threads.
            ms: if g == Group::Allocator {
                ms / threads
            } else {
                ms
            },
            flop: t.flop.load(Ordering::Relaxed) as f64,
            calls: t.calls.load(Ordering::Relaxed),
        }
    }))
}

impl Snapshot {
    /// `self - earlier`, group by group.
    pub fn since(&self, earlier: &Snapshot) -> Snapshot {
        let mut out = *self;
        for (o, e) in out.0.iter_mut().zip(&earlier.0) {
            o.ms -= e.ms;
            o.flop -= e.flop;
            o.calls -= e.calls;
        }
        out
    }

    /// `self + other`, group by group.
    pub fn plus(&self, other: &Snapshot) -> Snapshot {
        let mut out = *self;
        for (o, e) in out.0.iter_mut().zip(&other.0) {
            o.ms += e.ms;
            o.flop += e.flop;
            o.calls += e.calls;
        }
        out
    }

    /// Each total divided by `n` (a mean per step or chunk).
    pub fn per(&self, n: usize) -> Snapshot {
        let n = n.max(1);
        let mut out = *self;
        for o in &mut out.0 {
            o.ms /= n as f64;
            o.flop /= n as f64;
            o.calls /= n as u64;
        }
        out
    }

    /// The totals of `group`.
    pub fn get(&self, group: Group) -> GroupTotals {
        self.0[group.index()]
    }
}

/// One row of a profile table: a group's mean time per step (or chunk) and its FLOP rate.
#[derive(Debug, Clone, Serialize)]
pub struct ProfileRow {
    pub group: &'static str,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub ms: f64,
    /// Of the step's (or chunk's) time.
    pub share: f64,
    pub gflop: f64,
    pub gflops: Option<f64>,
    /// `gflops` over the measured fp32 peak.
    pub peak_fraction: Option<f64>,
}

/// Where a step (or a chunk) went, by op group.
#[derive(Debug, Clone, Serialize)]
pub struct Profile {
    /// The instruction set the kernels ran ([`super::isa::isa`]).
    pub isa: &'static str,
    /// The fp32 peak of the threads at that instruction set, measured ([`peak_gflops`]).
    pub peak_gflops: Option<f64>,
    /// The groups, then burn's own ops (what no timer covers), the optimizer and the total.
    pub rows: Vec<ProfileRow>,
}

/// The rows burn's own ops and the whole take in a profile.
pub const BURN_OPS: &str = "burn ops (elementwise, autodiff)";
pub const OPTIMIZER: &str = "optimizer (clip + AdamW)";
pub const TOTAL: &str = "total";

impl Profile {
    /// The profile of mean per-step group totals `forward` and `backward` (zero for a chunk)
    /// within mean phase times `[forward, backward, optimizer]` in ms.
    pub fn new(
        forward: &Snapshot,
        backward: &Snapshot,
        [fwd_ms, bwd_ms, opt_ms]: [f64; 3],
        peak_gflops: Option<f64>,
    ) -> Profile {
        let total_ms = fwd_ms + bwd_ms + opt_ms;
        let row = |group, forward_ms: f64, backward_ms: f64, flop: f64| {
            let ms = forward_ms + backward_ms;
            let gflops = (flop > 0.0 && ms > 0.0).then(|| flop / ms / 1e6);
            ProfileRow {
                group,
                forward_ms,
                backward_ms,
                ms,
                share: if total_ms > 0.0 { ms / total_ms } else { 0.0 },
                gflop: flop / 1e9,
                gflops,
                peak_fraction: gflops.zip(peak_gflops).map(|(g, p)| g / p),
            }
        };
        let mut rows = Vec::new();
        let mut covered = [0f64; 2];
        let mut flop = 0f64;
        for g in Group::ALL {
            let (f, b) = (forward.get(g), backward.get(g));
            if f.ms == 0.0 && b.ms == 0.0 {
                continue;
            }
            if g != Group::Allocator {
                covered[0] += f.ms;
                covered[1] += b.ms;
                flop += f.flop + b.flop;
            }
            rows.push(row(g.label(), f.ms, b.ms, f.flop + b.flop));
        }
        rows.push(row(
            BURN_OPS,
            (fwd_ms - covered[0]).max(0.0),
            (bwd_ms - covered[1]).max(0.0),
            0.0,
        ));
        if opt_ms > 0.0 {
            let mut r = row(OPTIMIZER, 0.0, 0.0, 0.0);
            r.ms = opt_ms;
            r.share = opt_ms / total_ms;
            rows.push(r);
        }
        let mut t = row(TOTAL, fwd_ms, bwd_ms, flop);
        t.ms = total_ms;
        t.share = 1.0;
        t.gflops = (flop > 0.0 && total_ms > 0.0).then(|| flop / total_ms / 1e6);
        t.peak_fraction = t.gflops.zip(peak_gflops).map(|(g, p)| g / p);
        rows.push(t);
        Profile {
            isa: super::isa::isa().name(),
            peak_gflops,
            rows,
        }
    }

    /// The profile as a text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "profile at {} (measured fp32 peak {}):\n{:<34}{:>10}{:>10}{:>10}{:>7}{:>9}{:>9}{:>7}\n",
            self.isa,
            self.peak_gflops
                .map_or("n/a".into(), |p| format!("{p:.0} GFLOP/s")),
            "group",
            "fwd ms",
            "bwd ms",
            "ms",
            "share",
            "GFLOP",
            "GFLOP/s",
            "peak"
        );
        for r in &self.rows {
            let opt = |v: Option<f64>, f: &dyn Fn(f64) -> String| v.map_or("".into(), f);
            s += &format!(
                "{:<34}{:>10.1}{:>10.1}{:>10.1}{:>6.1}%{:>9}{:>9}{:>7}\n",
                r.group,
                r.forward_ms,
                r.backward_ms,
                r.ms,
                r.share * 100.0,
                if r.gflop > 0.0 {
                    format!("{:.2}", r.gflop)
                } else {
                    String::new()
                },
                opt(r.gflops, &|g| format!("{g:.0}")),
                opt(r.peak_fraction, &|f| format!("{:.0}%", f * 100.0)),
            );
        }
        s
    }
}

/// The system allocator, timed while the profile is on: binaries that report a profile install
/// it as their `#[global_allocator]`.
pub struct TimedAlloc;

// SAFETY: every call is forwarded to the system allocator unchanged.
unsafe impl GlobalAlloc for TimedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let t = thread_clock();
        // SAFETY: as the caller promises.
        let p = unsafe { System.alloc(layout) };
        if let Some(t) = t {
            add(Group::Allocator, t.elapsed().as_nanos() as u64, 0, 1);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let t = thread_clock();
        // SAFETY: as the caller promises.
        let p = unsafe { System.alloc_zeroed(layout) };
        if let Some(t) = t {
            add(Group::Allocator, t.elapsed().as_nanos() as u64, 0, 1);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        let t = thread_clock();
        // SAFETY: as the caller promises.
        unsafe { System.dealloc(ptr, layout) };
        if let Some(t) = t {
            add(Group::Allocator, t.elapsed().as_nanos() as u64, 0, 0);
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let t = thread_clock();
        // SAFETY: as the caller promises.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if let Some(t) = t {
            add(Group::Allocator, t.elapsed().as_nanos() as u64, 0, 1);
        }
        p
    }
}

/// The fp32 peak of `threads` cores at `isa`, measured: each thread runs independent fused
/// multiply-adds on registers for about `millis` ms (`None` below AVX2, which has no FMA).
pub fn peak_gflops(isa: super::isa::Isa, threads: usize, millis: u64) -> Option<f64> {
    use rayon::prelude::*;
    let lanes = isa.f32_lanes();
    let run = peak_kernel(isa)?;
    let per_thread: Vec<f64> = (0..threads.max(1))
        .into_par_iter()
        .map(|_| {
            let start = Instant::now();
            let mut fmas = 0u64;
            while start.elapsed().as_millis() < millis as u128 {
                fmas += run();
            }
            (fmas * lanes as u64 * 2) as f64 / start.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    Some(per_thread.iter().sum())
}

/// One round of the peak loop: the vector FMAs it ran.
fn peak_kernel(isa: super::isa::Isa) -> Option<fn() -> u64> {
    #[cfg(target_arch = "x86_64")]
    {
        use super::isa::Isa;
        use std::arch::x86_64::*;
        const ROUNDS: u64 = 1 << 14;
        // 12 independent accumulators: more than FMA latency x ports on current cores.
        macro_rules! fma_loop {
            ($name:ident, $feat:literal, $t:ty, $set:ident, $fma:ident, $store:ident, $w:literal) => {
                #[target_feature(enable = $feat)]
                fn $name() -> u64 {
                    let (a, b) = ($set(0.999_9), $set(1e-7));
                    let mut acc = [$set(1.0); 12];
                    for _ in 0..ROUNDS {
                        for x in &mut acc {
                            *x = $fma(*x, a, b);
                        }
                    }
                    let mut sink = [0f32; $w];
                    for x in acc {
                        // SAFETY: `sink` holds one vector.
                        unsafe { $store(sink.as_mut_ptr(), x) };
                        std::hint::black_box(&sink);
                    }
                    ROUNDS * 12
                }
            };
        }
        fma_loop!(
            avx2,
            "avx2,fma",
            __m256,
            _mm256_set1_ps,
            _mm256_fmadd_ps,
            _mm256_storeu_ps,
            8
        );
        fma_loop!(
            avx512,
            "avx512f",
            __m512,
            _mm512_set1_ps,
            _mm512_fmadd_ps,
            _mm512_storeu_ps,
            16
        );
        match isa {
            // SAFETY (both): `isa` is at most what the CPU has.
            Isa::Avx512 => Some(|| unsafe { avx512() }),
            Isa::Avx2 => Some(|| unsafe { avx2() }),
            Isa::Sse | Isa::Generic => None,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_add_to_their_group_and_nested_spans_count_once() {
        // Other tests of this binary may run kernels meanwhile: their spans only add.
        set_enabled(true);
        let before = snapshot();
        {
            let mut outer = span(Group::Attention, 10).expect("enabled");
            assert!(
                span(Group::LayerNorm, 5).is_none(),
                "a nested span counts nothing"
            );
            outer.split_off(Group::Softmax, 0.25);
            std::thread::sleep(std::time::Duration::from_millis(4));
        }
        let d = snapshot().since(&before);
        let (a, s) = (d.get(Group::Attention), d.get(Group::Softmax));
        assert!(a.calls >= 1 && a.flop >= 10.0, "{a:?}");
        assert!(a.ms >= 2.9 && s.ms >= 0.9, "{a:?} {s:?}");
        assert_eq!(
            labelled(Group::FeedForward, linear_group),
            Group::FeedForward
        );
        assert_eq!(linear_group(), Group::OtherLinear);
        let p = Profile::new(&d, &Snapshot::default(), [10.0, 0.0, 0.0], Some(100.0));
        let rest = p
            .rows
            .iter()
            .find(|r| r.group == BURN_OPS)
            .expect("a rest row");
        let total = p.rows.last().expect("a total row");
        assert_eq!(total.group, TOTAL);
        // The rest is what the groups leave of the step, never below 0 (with other tests'
        // kernels in the window the groups can exceed this made-up 10 ms step).
        assert!((total.ms - 10.0).abs() < 1e-9);
        assert!(rest.ms >= 0.0 && rest.ms <= (10.0 - a.ms - s.ms).max(0.0) + 1e-9);
    }

    #[test]
    fn the_peak_loop_counts_fmas_where_the_cpu_has_them() {
        let isa = super::super::isa::isa();
        match peak_gflops(isa, 1, 20) {
            Some(g) => assert!(g > 1.0, "{isa}: {g} GFLOP/s"),
            None => assert!(isa < super::super::isa::Isa::Avx2),
        }
    }
}
