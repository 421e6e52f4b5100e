//! Writes two small datasets with act-data's writer (video cameras; PNG cameras) and, beside each,
//! the values it wrote, for tests/interop/check_written.py to compare against LeRobot's reading.
//!
//!     cargo run -p act-data --example write_check_dataset -- /tmp/act-written

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use act_data::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};
use act_data::{Dtype, Feature};
use safetensors::tensor::{Dtype as StDtype, TensorView};

fn main() -> anyhow::Result<()> {
    let out = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "/tmp/act-written".into()),
    );
    std::fs::create_dir_all(&out)?;
    let cams = [
        ("observation.images.top", 64usize, 96usize),
        ("observation.images.wrist", 48, 64),
    ];
    for (name, storage) in [
        ("written_video", ImageStorage::Video),
        ("written_png", ImageStorage::Png),
    ] {
        let f = Feature::new;
        let mut features = indexmap::IndexMap::new();
        features.insert("observation.state".to_string(), f(Dtype::Float32, &[5]));
        features.insert("action".to_string(), f(Dtype::Float32, &[5]));
        for (k, h, w) in cams {
            features.insert(k.to_string(), f(Dtype::Video, &[h, w, 3]));
        }
        let mut cfg = WriterConfig::new(20.0, features);
        cfg.image_storage = storage;
        cfg.data_files_size_in_mb = 0.003;
        cfg.video_files_size_in_mb = 0.03;
        let dir = out.join(name);
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        let mut w = DatasetWriter::create(&dir, cfg)?;
        let mut expected: Vec<(String, StDtype, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut index = 0usize;
        for (e, len) in [11usize, 6, 17].into_iter().enumerate() {
            let state: Vec<f32> = (0..len * 5)
                .map(|i| ((i + 13 * e) as f32 * 0.29).sin())
                .collect();
            let action: Vec<f32> = (0..len * 5)
                .map(|i| ((i + 13 * e) as f32 * 0.31).cos())
                .collect();
            let mut images = BTreeMap::new();
            for (k, h, wd) in cams {
                let mut v = Vec::with_capacity(len * h * wd * 3);
                for t in 0..len {
                    for y in 0..h {
                        for x in 0..wd {
                            v.extend_from_slice(&[
                                ((x * 2 + t * 5 + e * 9) % 256) as u8,
                                ((y * 3 + t) % 256) as u8,
                                ((x + y) % 200) as u8,
                            ]);
                        }
                    }
                }
                for t in 0..len {
                    let frame = &v[t * h * wd * 3..(t + 1) * h * wd * 3];
                    let mut chw = vec![0u8; h * wd * 3];
                    for p in 0..h * wd {
                        for c in 0..3 {
                            chw[c * h * wd + p] = frame[p * 3 + c];
                        }
                    }
                    expected.push((
                        format!("{}/{k}", index + t),
                        StDtype::U8,
                        vec![3, h, wd],
                        chw,
                    ));
                }
                images.insert(k.to_string(), v);
            }
            for t in 0..len {
                for (k, v) in [("observation.state", &state), ("action", &action)] {
                    let row: Vec<u8> = bytemuck::cast_slice(&v[t * 5..(t + 1) * 5]).to_vec();
                    expected.push((format!("{}/{k}", index + t), StDtype::F32, vec![5], row));
                }
            }
            w.add_episode(EpisodeData {
                tasks: vec![format!("task {}", e % 2); len],
                numeric: BTreeMap::from([
                    ("observation.state".into(), state),
                    ("action".into(), action),
                ]),
                images,
                timestamps: None,
            })?;
            index += len;
        }
        w.finish()?;
        expected.push((
            "frames".into(),
            StDtype::I64,
            vec![1],
            bytemuck::cast_slice(&[index as i64]).to_vec(),
        ));
        let views: Vec<(String, TensorView<'_>)> = expected
            .iter()
            .map(|(k, d, s, b)| Ok((k.clone(), TensorView::new(*d, s.clone(), b)?)))
            .collect::<anyhow::Result<_>>()?;
        let bytes = safetensors::serialize(views, None::<HashMap<String, String>>)?;
        std::fs::write(out.join(format!("{name}.expected.safetensors")), bytes)?;
        println!("wrote {}", dir.display());
    }
    Ok(())
}
