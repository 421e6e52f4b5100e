//! `act-infer serve-bench`: clients in a closed loop at a fixed rate against a server, each
//! sending observations shaped from the server's metadata, as a robot's control loop would. It
//! reports request latency, the server's infer time, the overhead (latency minus infer: wire,
//! msgpack, queueing), the deadlines missed at the period and the rate achieved.

use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::protocol::{self, Metadata};
use crate::remote::{self, RemoteError};
use crate::{InferError, Observation};

#[derive(Debug, Clone)]
pub struct ServeBenchConfig {
    pub url: String,
    pub api_key: Option<String>,
    pub hz: f64,
    pub seconds: f64,
    pub clients: usize,
    /// Camera frames sent at this HxW (uint8, resized by the server); the checkpoint's size when None.
    pub frame_size: Option<(usize, usize)>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

impl Stats {
    fn of(mut v: Vec<f64>) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| crate::bench::quantile(&v, p);
        Self {
            p50_ms: q(0.5),
            p90_ms: q(0.9),
            p99_ms: q(0.99),
            max_ms: v[v.len() - 1],
            mean_ms: v.iter().sum::<f64>() / v.len() as f64,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ServeBenchReport {
    pub url: String,
    pub mode: String,
    pub clients: usize,
    pub hz: f64,
    pub seconds: f64,
    pub frame_bytes: usize,
    pub requests: usize,
    /// Requests per second per client.
    pub rate_hz: f64,
    pub latency: Stats,
    /// The server's network time (`server_timing.infer_ms`), over requests that ran it.
    pub infer: Stats,
    /// Latency minus the server's infer time, over every request.
    pub overhead: Stats,
    /// The server's decode time.
    pub decode: Stats,
    /// Requests whose reply came later than one period after they were sent.
    pub missed: usize,
    pub missed_share: f64,
}

/// An observation of the server's shapes: fixed pseudo-random vectors and uint8 frames.
pub fn observation(meta: &Metadata, frame_size: Option<(usize, usize)>) -> Observation {
    crate::bench::observation_of(
        meta.state_dim,
        meta.env_state_dim,
        &meta.cameras,
        frame_size,
    )
}

#[derive(Default)]
struct Samples {
    latency: Vec<f64>,
    infer: Vec<f64>,
    overhead: Vec<f64>,
    decode: Vec<f64>,
    missed: usize,
}

fn client_loop(
    cfg: &ServeBenchConfig,
    done: &AtomicUsize,
    missed_live: &AtomicUsize,
) -> Result<Samples, RemoteError> {
    let mut c = remote::connect(&cfg.url, cfg.api_key.as_deref())?;
    c.set_timeout(Some(Duration::from_secs(30)));
    let frame = protocol::encode_observation(&observation(c.metadata(), cfg.frame_size), false);
    let period = Duration::from_secs_f64(1.0 / cfg.hz);
    let mut s = Samples::default();
    let start = Instant::now();
    let end = Duration::from_secs_f64(cfg.seconds);
    let mut k: u32 = 0;
    loop {
        let due = period * k;
        if due >= end {
            break;
        }
        if let Some(wait) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        let t = Instant::now();
        let (_, timing) = c.request(frame.clone())?;
        let lat = t.elapsed().as_secs_f64() * 1e3;
        s.latency.push(lat);
        if timing.infer_ms > 0.0 {
            s.infer.push(timing.infer_ms);
        }
        s.overhead.push(lat - timing.infer_ms);
        s.decode.push(timing.decode_ms);
        if lat > period.as_secs_f64() * 1e3 {
            s.missed += 1;
            missed_live.fetch_add(1, Ordering::Relaxed);
        }
        done.fetch_add(1, Ordering::Relaxed);
        // The next tick on the period's grid; ticks already past are skipped, as a control loop
        // that overran would.
        let elapsed = start.elapsed();
        k = (k + 1).max((elapsed.as_secs_f64() / period.as_secs_f64()).ceil() as u32);
    }
    c.close();
    Ok(s)
}

pub fn run(cfg: &ServeBenchConfig) -> Result<ServeBenchReport, InferError> {
    if !(cfg.hz > 0.0 && cfg.seconds > 0.0 && cfg.clients > 0) {
        return Err(InferError::Serve(
            "--hz, --seconds and --clients must be positive".into(),
        ));
    }
    let probe = remote::connect(&cfg.url, cfg.api_key.as_deref())?;
    let meta = probe.metadata().clone();
    probe.close();
    let frame_bytes =
        protocol::encode_observation(&observation(&meta, cfg.frame_size), false).len();
    let done = Arc::new(AtomicUsize::new(0));
    let missed = Arc::new(AtomicUsize::new(0));
    let handles: Vec<_> = (0..cfg.clients)
        .map(|_| {
            let (cfg, done, missed) = (cfg.clone(), done.clone(), missed.clone());
            std::thread::spawn(move || client_loop(&cfg, &done, &missed))
        })
        .collect();
    live_progress(cfg, &handles, &done, &missed);
    let mut all = Samples::default();
    for h in handles {
        let s = h
            .join()
            .map_err(|_| InferError::Serve("a client thread panicked".into()))??;
        all.latency.extend(s.latency);
        all.infer.extend(s.infer);
        all.overhead.extend(s.overhead);
        all.decode.extend(s.decode);
        all.missed += s.missed;
    }
    let requests = all.latency.len();
    Ok(ServeBenchReport {
        url: cfg.url.clone(),
        mode: meta.mode.name().into(),
        clients: cfg.clients,
        hz: cfg.hz,
        seconds: cfg.seconds,
        frame_bytes,
        requests,
        rate_hz: requests as f64 / cfg.seconds / cfg.clients as f64,
        missed: all.missed,
        missed_share: all.missed as f64 / requests.max(1) as f64,
        latency: Stats::of(all.latency),
        infer: Stats::of(all.infer),
        overhead: Stats::of(all.overhead),
        decode: Stats::of(all.decode),
    })
}

/// A live line while the clients run: an indicatif bar on a terminal, a plain line every 5 s
/// otherwise.
fn live_progress<T>(
    cfg: &ServeBenchConfig,
    handles: &[std::thread::JoinHandle<T>],
    done: &AtomicUsize,
    missed: &AtomicUsize,
) {
    let start = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let bar = tty.then(|| {
        let b = indicatif::ProgressBar::new(cfg.seconds.ceil() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("serve-bench [{bar:30}] {pos}/{len} s {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    let mut last_line = Instant::now();
    while handles.iter().any(|h| !h.is_finished()) {
        std::thread::sleep(Duration::from_millis(200));
        let t = start.elapsed().as_secs_f64();
        let n = done.load(Ordering::Relaxed);
        let msg = format!(
            "{n} requests, {:.1} Hz a client, {} missed",
            n as f64 / t.max(1e-9) / cfg.clients as f64,
            missed.load(Ordering::Relaxed)
        );
        match &bar {
            Some(b) => {
                b.set_position(t as u64);
                b.set_message(msg);
            }
            None if last_line.elapsed() >= Duration::from_secs(5) => {
                eprintln!("serve-bench {t:.0}/{:.0} s: {msg}", cfg.seconds);
                last_line = Instant::now();
            }
            None => {}
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
}
