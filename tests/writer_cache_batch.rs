//! The writer, the frame cache and the batch loader on real files: a dataset written by act-data
//! reads back with the same values; the cache returns the decoded frames and is rebuilt only when a
//! source changes; batches come in the same seeded order for any number of workers.

use crate::common;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use act_data::batch::{BatchLoader, LoaderConfig, epoch_order};
use act_data::cache::FrameCache;
use act_data::chunk::ChunkConfig;
use act_data::sample::{DirectFrames, FrameSource};
use act_data::stats::sample_indices;
use act_data::video::Codec;
use act_data::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};
use act_data::{Dtype, Feature, LeRobotDataset};
use common::fixtures;
use indexmap::IndexMap;

const H: usize = 64;
const W: usize = 72;

fn feature(dtype: Dtype, shape: &[usize]) -> Feature {
    Feature::new(dtype, shape)
}

fn gradient(ep: usize, t: usize, h: usize, w: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            v.push(((x * 3 + t * 4 + ep * 10) % 256) as u8);
            v.push(((y * 3 + t * 2) % 256) as u8);
            v.push(((x + y + t) % 256) as u8);
        }
    }
    v
}

fn episode(ep: usize, len: usize) -> EpisodeData {
    let state: Vec<f32> = (0..len * 4)
        .map(|i| ((i + ep * 7) as f32 * 0.37).sin())
        .collect();
    let action: Vec<f32> = (0..len * 4)
        .map(|i| ((i + ep * 7) as f32 * 0.41).cos())
        .collect();
    let top: Vec<u8> = (0..len).flat_map(|t| gradient(ep, t, H, W)).collect();
    let wrist: Vec<u8> = (0..len).flat_map(|t| gradient(ep + 3, t, 16, 24)).collect();
    EpisodeData {
        tasks: vec![
            if ep.is_multiple_of(2) {
                "pick".into()
            } else {
                "place".into()
            };
            len
        ],
        numeric: BTreeMap::from([
            ("observation.state".into(), state),
            ("action".into(), action),
        ]),
        images: BTreeMap::from([
            ("observation.images.top".into(), top),
            ("observation.images.wrist".into(), wrist),
        ]),
        timestamps: None,
    }
}

fn config(storage: ImageStorage, codec: Codec) -> WriterConfig {
    let mut features = IndexMap::new();
    features.insert(
        "observation.state".to_string(),
        feature(Dtype::Float32, &[4]),
    );
    features.insert("action".to_string(), feature(Dtype::Float32, &[4]));
    features.insert(
        "observation.images.top".to_string(),
        feature(Dtype::Video, &[H, W, 3]),
    );
    features.insert(
        "observation.images.wrist".to_string(),
        feature(Dtype::Video, &[16, 24, 3]),
    );
    let mut c = WriterConfig::new(25.0, features);
    c.image_storage = storage;
    c.codec = codec;
    // Tiny shards, so the round trip covers several data and video files.
    c.data_files_size_in_mb = 0.001;
    c.video_files_size_in_mb = 0.004;
    c
}

fn write(dir: &Path, storage: ImageStorage, codec: Codec, lengths: &[usize]) -> LeRobotDataset {
    let mut w = DatasetWriter::create(dir, config(storage, codec)).unwrap();
    for (e, &n) in lengths.iter().enumerate() {
        w.add_episode(episode(e, n)).unwrap();
    }
    let path = w.finish().unwrap();
    LeRobotDataset::open(path).unwrap()
}

fn check_round_trip(storage: ImageStorage, codec: Codec) {
    let tmp = tempfile::tempdir().unwrap();
    let lengths = [9, 14, 6];
    let ds = write(&tmp.path().join("ds"), storage, codec, &lengths);
    assert_eq!(ds.num_frames(), 29);
    assert_eq!(ds.tasks, vec!["pick", "place"]);
    assert_eq!(
        ds.episodes.iter().map(|e| e.length).collect::<Vec<_>>(),
        lengths
    );
    let frames = DirectFrames::new(&ds, None);
    let mut worst = 0f64;
    for (e, &n) in lengths.iter().enumerate() {
        let want = episode(e, n);
        let ep = &ds.episodes[e];
        for key in ["observation.state", "action"] {
            let got: Vec<f32> = (ep.dataset_from_index..ep.dataset_to_index)
                .flat_map(|i| ds.numeric[key].row(i).to_vec())
                .collect();
            assert_eq!(got, want.numeric[key], "episode {e} `{key}`");
        }
        for t in 0..n {
            let got = frames
                .frame("observation.images.top", ep.dataset_from_index + t)
                .unwrap();
            let exp = gradient(e, t, H, W);
            let mean = got
                .iter()
                .zip(&exp)
                .map(|(a, b)| a.abs_diff(*b) as f64)
                .sum::<f64>()
                / exp.len() as f64;
            if storage == ImageStorage::Video && t + 1 < n {
                // The decoded frame is nearer its own source than the next frame's: no off-by-one.
                let next = gradient(e, t + 1, H, W);
                let to_next = got
                    .iter()
                    .zip(&next)
                    .map(|(a, b)| a.abs_diff(*b) as f64)
                    .sum::<f64>()
                    / exp.len() as f64;
                assert!(
                    mean < to_next,
                    "episode {e} frame {t}: {mean:.2} to its source, {to_next:.2} to the next"
                );
            }
            worst = worst.max(mean);
            assert_eq!(
                ds.timestamp[ep.dataset_from_index + t],
                (t as f64 / 25.0) as f32
            );
        }
    }
    match storage {
        ImageStorage::Png => assert_eq!(worst, 0.0, "PNG frames are lossless"),
        ImageStorage::Video => assert!(
            worst <= 4.0,
            "video frames within codec error, worst mean abs {worst:.2}"
        ),
    }
    let stats = ds.stats.as_ref().expect("writer stores stats");
    assert_eq!(stats.0["action"].count, 29);
    assert_eq!(stats.0["observation.images.top"].shape, vec![3, 1, 1]);
    let sampled: u64 = lengths
        .iter()
        .map(|&n| sample_indices(n).len() as u64)
        .sum();
    assert_eq!(stats.0["observation.images.top"].count, sampled);
    // Several shards were written.
    let files: std::collections::BTreeSet<_> =
        ds.episodes.iter().map(|e| e.data_file.clone()).collect();
    assert!(files.len() > 1, "data sharded: {files:?}");
    // Shard limits are set for the AV1 sizes of these frames.
    if storage == ImageStorage::Video && codec == Codec::Av1 {
        let vids: std::collections::BTreeSet<_> = ds
            .episodes
            .iter()
            .map(|e| e.videos["observation.images.top"].file.clone())
            .collect();
        assert!(vids.len() > 1, "video sharded: {vids:?}");
        let appended = ds
            .episodes
            .iter()
            .any(|e| e.videos["observation.images.top"].from_timestamp > 0.0);
        assert!(
            appended,
            "some episode was appended to a shard that already held one"
        );
    }
}

#[test]
fn written_video_dataset_reads_back() {
    check_round_trip(ImageStorage::Video, Codec::Av1);
}

#[test]
fn written_h264_dataset_reads_back() {
    check_round_trip(ImageStorage::Video, Codec::H264);
}

#[test]
fn written_png_dataset_reads_back_exactly() {
    check_round_trip(ImageStorage::Png, Codec::Av1);
}

#[test]
fn writer_rejects_nan_and_bad_shapes_and_never_overwrites() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let mut w = DatasetWriter::create(&dir, config(ImageStorage::Png, Codec::Av1)).unwrap();
    let mut bad = episode(0, 5);
    bad.numeric.get_mut("action").unwrap()[7] = f32::NAN;
    let e = w.add_episode(bad).unwrap_err().to_string();
    assert!(e.contains("`action`") && e.contains("frame 1"), "{e}");
    let mut bad = episode(0, 5);
    bad.images.get_mut("observation.images.top").unwrap().pop();
    let e = w.add_episode(bad).unwrap_err().to_string();
    assert!(e.contains("observation.images.top"), "{e}");
    drop(w);
    assert!(
        !dir.exists(),
        "an unfinished dataset never appears at its destination"
    );
    std::fs::create_dir_all(&dir).unwrap();
    assert!(DatasetWriter::create(&dir, config(ImageStorage::Png, Codec::Av1)).is_err());
}

#[test]
fn frame_cache_matches_decoder_and_invalidates_on_change() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixtures().join("v30_mixed");
    let ds = LeRobotDataset::open(&src).unwrap();
    let keys = ds.camera_keys();
    let cache = FrameCache::open_or_build(&ds, tmp.path(), &keys, None).unwrap();
    let direct = DirectFrames::new(&ds, None);
    for key in &keys {
        for i in [0, 11, 12, 18, 38] {
            assert_eq!(
                cache.frame(key, i).unwrap(),
                direct.frame(key, i).unwrap(),
                "{key}[{i}]"
            );
        }
    }
    let store = std::fs::read_dir(act_data::cache::dataset_dir(tmp.path(), &ds))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            p.to_string_lossy().contains("observation.images.top")
                && p.extension().is_some_and(|e| e == "u8")
        })
        .unwrap();
    let built = std::fs::metadata(&store).unwrap().modified().unwrap();
    drop(cache);
    // Reused: same inode, not rewritten.
    let _again = FrameCache::open_or_build(&ds, tmp.path(), &keys, None).unwrap();
    assert_eq!(
        std::fs::metadata(&store).unwrap().modified().unwrap(),
        built
    );

    // A changed source (here a copy whose video file has a new mtime) rebuilds.
    let (_t, copy) = common::copy_fixture("v30_mixed");
    let ds2 = LeRobotDataset::open(&copy).unwrap();
    let c2 = FrameCache::open_or_build(&ds2, tmp.path(), &keys, Some((32, 40))).unwrap();
    assert_eq!(c2.frame_size("observation.images.top").unwrap(), (32, 40));
    let dir2 = act_data::cache::dataset_dir(tmp.path(), &ds2);
    let manifest = dir2.join("observation.images.top.32x40.json");
    let before = std::fs::read_to_string(&manifest).unwrap();
    let video = copy.join("videos/observation.images.top/chunk-000/file-000.mp4");
    let f = std::fs::File::options().write(true).open(&video).unwrap();
    f.set_modified(std::time::SystemTime::now() + std::time::Duration::from_secs(5))
        .unwrap();
    drop(f);
    let _c3 = FrameCache::open_or_build(&ds2, tmp.path(), &keys, Some((32, 40))).unwrap();
    let after = std::fs::read_to_string(&manifest).unwrap();
    assert_ne!(before, after, "changed source must rebuild the cache");
}

#[test]
fn batches_are_seeded_and_independent_of_worker_count() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = Arc::new(LeRobotDataset::open(fixtures().join("v30_mixed")).unwrap());
    let keys = ds.camera_keys();
    let cache = Arc::new(FrameCache::open_or_build(&ds, tmp.path(), &keys, None).unwrap());
    let indices: Vec<usize> = (0..ds.num_frames()).collect();
    let chunk = ChunkConfig {
        chunk_size: 10,
        n_obs_steps: 1,
    };
    let run = |workers: usize, seed: u64| {
        let cfg = LoaderConfig {
            batch_size: 8,
            num_workers: workers,
            seed,
            ..Default::default()
        };
        let loader =
            BatchLoader::new(ds.clone(), cache.clone(), indices.clone(), chunk, cfg).unwrap();
        loader.epoch(0, 0).map(|b| b.unwrap()).collect::<Vec<_>>()
    };
    let one = run(1, 7);
    let three = run(3, 7);
    assert_eq!(one.len(), 39 / 8);
    assert_eq!(one, three);
    assert_ne!(
        one[0].entries["index"],
        run(1, 8)[0].entries["index"],
        "another seed, another order"
    );
    assert_ne!(
        epoch_order(&indices, 7, 0, true),
        epoch_order(&indices, 7, 1, true)
    );

    let device = burn::tensor::Device::flex();
    let b = &one[0];
    let state = b.float::<2>("observation.state", &device).unwrap();
    assert_eq!(state.dims(), [8, 6]);
    let action = b.float::<3>("action", &device).unwrap();
    assert_eq!(action.dims(), [8, 10, 6]);
    let pad = b.bool::<2>("action_is_pad", &device).unwrap();
    assert_eq!(pad.dims(), [8, 10]);
    let img = b.float::<4>("observation.images.top", &device).unwrap();
    assert_eq!(img.dims(), [8, 3, 64, 80]);
    assert!(
        b.float::<3>("observation.state", &device).is_err(),
        "rank mismatch is an error"
    );
    // Resume: skipping k batches gives the tail of the same epoch.
    let cfg = LoaderConfig {
        batch_size: 8,
        num_workers: 2,
        seed: 7,
        ..Default::default()
    };
    let loader = BatchLoader::new(ds.clone(), cache.clone(), indices.clone(), chunk, cfg).unwrap();
    let tail: Vec<_> = loader.epoch(0, 2).map(|b| b.unwrap()).collect();
    assert_eq!(tail, one[2..]);
}
