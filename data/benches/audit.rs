//! The temporal audit's run time on 50 episodes of 400 frames (ALOHA-sized, state-only, 14-D),
//! in-process and through the `act-data audit` command (which also opens the dataset).
//!
//!     cargo bench -p act-data --bench audit --profile dev

use std::collections::BTreeMap;
use std::time::Instant;

use act_data::audit::{AuditConfig, audit_dataset};
use act_data::writer::{DatasetWriter, EpisodeData, WriterConfig};
use act_data::{Dtype, Feature, LeRobotDataset};

fn main() -> anyhow::Result<()> {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| "target".into());
    let dir = target.join("bench-data/act-bench-audit-50x400");
    if !dir.join("meta/info.json").exists() {
        let mut f = indexmap::IndexMap::new();
        f.insert(
            "observation.state".to_string(),
            Feature::new(Dtype::Float32, &[14]),
        );
        f.insert("action".to_string(), Feature::new(Dtype::Float32, &[14]));
        let mut w = DatasetWriter::create(&dir, WriterConfig::new(50.0, f))?;
        for e in 0..50 {
            let v: Vec<f32> = (0..400 * 14)
                .map(|i| ((i + e) as f32 * 0.001).sin())
                .collect();
            // Timing noise of ±1 ms, as a real recorder has.
            let ts: Vec<f32> = (0..400)
                .map(|i| (i as f64 * 0.02 + 0.001 * ((i * 7 + e) % 3) as f64) as f32)
                .collect();
            w.add_episode(EpisodeData {
                tasks: vec!["t".into(); 400],
                numeric: BTreeMap::from([
                    ("observation.state".into(), v.clone()),
                    ("action".into(), v),
                ]),
                images: BTreeMap::new(),
                timestamps: Some(ts),
            })?;
        }
        w.finish()?;
    }
    let ds = LeRobotDataset::open(&dir)?;
    let cfg = AuditConfig {
        expected_fps: 50.0,
        expected_frames: None,
    };
    let mut times = Vec::new();
    for _ in 0..50 {
        let t = Instant::now();
        std::hint::black_box(audit_dataset(&ds, &cfg));
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let mut open = Vec::new();
    for _ in 0..10 {
        let t = Instant::now();
        std::hint::black_box(LeRobotDataset::open(&dir)?);
        open.push(t.elapsed().as_secs_f64() * 1e3);
    }
    open.sort_by(f64::total_cmp);
    println!(
        "audit of 50 episodes x 400 frames: median {:.3} ms (p90 {:.3} ms) in-process; opening the dataset median {:.1} ms; {}",
        times[25],
        times[45],
        open[5],
        dir.display()
    );
    Ok(())
}
