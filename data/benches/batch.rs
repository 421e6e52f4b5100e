//! Batch assembly from the frame cache: samples per second at batch 8, chunk 100, for one
//! 480x640 camera and for 96x128 (ALOHA-like: 14-D state and action, 4 episodes of 100 frames).
//!
//!     cargo bench -p act-data --bench batch --profile dev
//!
//! (`--profile dev` reuses the test build: every crate there is compiled at opt-level 3.)
//!
//! The datasets are written once with act-data's writer (AV1 video) under
//! $CARGO_TARGET_DIR/bench-data/ and kept, so LeRobot's DataLoader can be timed on the very same
//! files: tests/interop/bench_lerobot_loader.py <dataset>.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use act_data::batch::{BatchLoader, LoaderConfig};
use act_data::cache::FrameCache;
use act_data::chunk::ChunkConfig;
use act_data::writer::{DatasetWriter, EpisodeData, WriterConfig};
use act_data::{Dtype, Feature, LeRobotDataset};

const EPISODES: usize = 4;
const LEN: usize = 100;

fn bench_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("target"));
    target.join("bench-data")
}

fn make(dir: &Path, h: usize, w: usize) -> anyhow::Result<()> {
    let f = Feature::new;
    let mut features = indexmap::IndexMap::new();
    features.insert("observation.state".to_string(), f(Dtype::Float32, &[14]));
    features.insert("action".to_string(), f(Dtype::Float32, &[14]));
    features.insert(
        "observation.images.top".to_string(),
        f(Dtype::Video, &[h, w, 3]),
    );
    let mut wr = DatasetWriter::create(dir, WriterConfig::new(50.0, features))?;
    for e in 0..EPISODES {
        let state: Vec<f32> = (0..LEN * 14)
            .map(|i| ((i + e) as f32 * 0.01).sin())
            .collect();
        let mut img = Vec::with_capacity(LEN * h * w * 3);
        for t in 0..LEN {
            for y in 0..h {
                for x in 0..w {
                    img.extend_from_slice(&[
                        ((x + t) % 256) as u8,
                        ((y + 2 * t) % 256) as u8,
                        ((x + y + e * 30) % 256) as u8,
                    ]);
                }
            }
        }
        wr.add_episode(EpisodeData {
            tasks: vec!["transfer the cube".into(); LEN],
            numeric: BTreeMap::from([
                ("observation.state".into(), state.clone()),
                ("action".into(), state),
            ]),
            images: BTreeMap::from([("observation.images.top".into(), img)]),
            timestamps: None,
        })?;
    }
    wr.finish()?;
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let device = burn::tensor::Device::flex();
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
    for (h, w) in [(480, 640), (96, 128)] {
        let dir = bench_dir().join(format!("act-bench-{h}x{w}"));
        if !dir.join("meta/info.json").exists() {
            make(&dir, h, w)?;
        }
        let ds = Arc::new(LeRobotDataset::open(&dir)?);
        let keys = ds.camera_keys();
        let t0 = Instant::now();
        let cache_root = bench_dir().join("cache");
        let cache = Arc::new(FrameCache::open_or_build(&ds, &cache_root, &keys, None)?);
        let open_s = t0.elapsed().as_secs_f64();
        let indices: Vec<usize> = (0..ds.num_frames()).collect();
        let cfg = LoaderConfig {
            batch_size: 8,
            num_workers: workers,
            seed: 1000,
            ..Default::default()
        };
        let loader = BatchLoader::new(ds.clone(), cache, indices, ChunkConfig::default(), cfg)?;
        let mut rates = Vec::new();
        for epoch in 0..5 {
            let t = Instant::now();
            let mut n = 0;
            for b in loader.epoch(epoch, 0) {
                let mut b = b?;
                // Into burn tensors, as the training loop receives them.
                let img = b.take_float::<4>("observation.images.top", &device)?;
                let act = b.take_float::<3>("action", &device)?;
                let pad = b.bool::<2>("action_is_pad", &device)?;
                let st = b.float::<2>("observation.state", &device)?;
                std::hint::black_box((img, act, pad, st));
                n += b.size;
            }
            rates.push(n as f64 / t.elapsed().as_secs_f64());
        }
        let med = median(&mut rates);
        println!(
            "batch assembly {h}x{w}: median {med:.0} samples/s over 5 epochs (batch 8, chunk 100, {workers} workers, into Flex tensors); cache open/build {open_s:.2} s; dataset {}",
            dir.display()
        );
        println!(
            "{{\"bench\":\"batch_assembly\",\"height\":{h},\"width\":{w},\"samples_per_s\":{med:.1},\"workers\":{workers}}}"
        );
    }
    Ok(())
}
