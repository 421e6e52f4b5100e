//! RLDS conversion throughput, both directions, on 50 episodes of 400 steps with one 96x128
//! camera (ALOHA-sized, 20,000 frames): `act-data export --to rlds` (LeRobot to TFRecord, PNG
//! frames) and `act-data convert --from rlds` (TFRecord to LeRobot, frames stored as PNG, and
//! as the default AV1 video once). Medians of 3 runs, in frames per second.
//!
//!     cargo bench -p act-data --bench rlds --profile dev
//!
//! TFDS's own read speed on the same files: tests/interop/check_rlds_export.py --time DIR.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use act_data::rlds::{ExportConfig, ImportConfig, export, import};
use act_data::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};
use act_data::{Dtype, Feature};

const EPISODES: usize = 50;
const STEPS: usize = 400;
const H: usize = 96;
const W: usize = 128;

fn write_source(dir: &Path) -> anyhow::Result<()> {
    let mut f = indexmap::IndexMap::new();
    f.insert(
        "observation.state".to_string(),
        Feature::new(Dtype::Float32, &[14]),
    );
    f.insert(
        "observation.images.top".to_string(),
        Feature::new(Dtype::Image, &[H, W, 3]),
    );
    f.insert("action".to_string(), Feature::new(Dtype::Float32, &[14]));
    let mut cfg = WriterConfig::new(50.0, f);
    cfg.image_storage = ImageStorage::Png;
    let mut w = DatasetWriter::create(dir, cfg)?;
    for e in 0..EPISODES {
        let v: Vec<f32> = (0..STEPS * 14)
            .map(|i| ((i + e) as f32 * 0.001).sin())
            .collect();
        // A moving gradient with a block: PNG-compressible like a rendered scene, not trivially.
        let mut img = vec![0u8; STEPS * H * W * 3];
        for (t, frame) in img.chunks_exact_mut(H * W * 3).enumerate() {
            for y in 0..H {
                for x in 0..W {
                    let p = (y * W + x) * 3;
                    let inside = (x + t / 4) % W < 24 && (40..64).contains(&y);
                    frame[p] = if inside { 220 } else { (x * 2) as u8 };
                    frame[p + 1] = (y * 2 + e) as u8;
                    frame[p + 2] = ((x + y + t) % 256) as u8;
                }
            }
        }
        w.add_episode(EpisodeData {
            tasks: vec!["transfer the cube".into(); STEPS],
            numeric: BTreeMap::from([
                ("observation.state".into(), v.clone()),
                ("action".into(), v),
            ]),
            images: BTreeMap::from([("observation.images.top".into(), img)]),
            timestamps: None,
        })?;
    }
    w.finish()?;
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| "target".into());
    let root = target.join("bench-data/act-bench-rlds-50x400");
    let src = root.join("lerobot");
    if !src.join("meta/info.json").exists() {
        let _ = std::fs::remove_dir_all(&root);
        write_source(&src)?;
    }
    let frames = (EPISODES * STEPS) as f64;
    let rlds = root.join("rlds");
    let mut export_s = Vec::new();
    for _ in 0..3 {
        let _ = std::fs::remove_dir_all(&rlds);
        let t = Instant::now();
        export(&src, &rlds, &ExportConfig::default())?;
        export_s.push(t.elapsed().as_secs_f64());
    }
    let mut import_s = Vec::new();
    let back = root.join("back");
    for _ in 0..3 {
        let _ = std::fs::remove_dir_all(&back);
        let t = Instant::now();
        let cfg = ImportConfig {
            image_storage: ImageStorage::Png,
            ..Default::default()
        };
        import(&rlds, &back, &cfg)?;
        import_s.push(t.elapsed().as_secs_f64());
    }
    let _ = std::fs::remove_dir_all(&back);
    let t = Instant::now();
    import(&rlds, &back, &ImportConfig::default())?;
    let import_video_s = t.elapsed().as_secs_f64();
    let bytes: u64 = std::fs::read_dir(&rlds)?
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    let (e, i) = (median(export_s.clone()), median(import_s.clone()));
    println!(
        "{}",
        serde_json::json!({
            "dataset": format!("{EPISODES} episodes x {STEPS} steps, 14-D state and action, one {H}x{W} camera"),
            "rlds_dir": rlds,
            "rlds_mb": bytes as f64 / 1048576.0,
            "export_png_s": export_s,
            "export_frames_per_s": frames / e,
            "import_png_storage_s": import_s,
            "import_frames_per_s": frames / i,
            "import_video_storage_s": import_video_s,
            "import_video_frames_per_s": frames / import_video_s,
            "threads": rayon_threads(),
        })
    );
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
