//! The chunk time after the process has been idle, as a step-mode server's action queue sees it
//! (one prediction every n_action_steps ticks), beside back-to-back chunks.
//!
//!     cargo run -p act-infer --example time_idle_chunk -- state-only 2000 8
//!
//! Arguments: preset (state-only, aloha96x128, aloha), idle ms between chunks, rounds.

use std::time::{Duration, Instant};

use act_infer::Policy;
use act_model::Preset;
use burn::tensor::Device;
use clap::ValueEnum;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let preset = Preset::from_str(args.get(1).map_or("state-only", |s| s), true).expect("preset");
    let idle: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2000);
    let rounds: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(8);
    let (c, cams, name) = preset.config();
    let p = Policy::random(c, cams, &Device::flex(), true).expect("policy");
    let obs = act_infer::bench::observation(&p);
    let time = || {
        let t = Instant::now();
        p.predict_chunk(&obs).expect("chunk");
        t.elapsed().as_secs_f64() * 1e3
    };
    for _ in 0..3 {
        time();
    }
    let hot: Vec<f64> = (0..rounds).map(|_| time()).collect();
    let cold: Vec<f64> = (0..rounds)
        .map(|_| {
            std::thread::sleep(Duration::from_millis(idle));
            time()
        })
        .collect();
    println!("{name}: back to back {hot:.1?} ms");
    println!("{name}: after {idle} ms idle {cold:.1?} ms");
}
