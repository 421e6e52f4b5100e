//! RLDS import against what TFDS itself returns for a dataset TFDS wrote
//! (tests/interop/make_rlds_fixtures.py), the LeRobot -> RLDS -> LeRobot round trip, and the
//! bad-input errors.

use std::path::{Path, PathBuf};

use act_data::LeRobotDataset;
use act_data::rlds::example::{Example, Feature, Kind};
use act_data::rlds::tfrecord::{Records, write_record};
use act_data::rlds::{ExportConfig, ImageFormat, ImportConfig, export, import};
use act_data::writer::ImageStorage;
use prost::Message;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn png_import() -> ImportConfig {
    ImportConfig {
        image_storage: ImageStorage::Png,
        ..Default::default()
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
    }
}

fn f32s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    bytemuck::pod_collect_to_vec(t.data())
}

#[test]
fn import_matches_what_tfds_returns() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    let report = import(&fixtures().join("rlds_tfds"), &out, &png_import()).unwrap();
    assert_eq!(report.fps, 10.0, "fps from metadata.json");
    assert_eq!(report.shards.len(), 2);
    let ds = LeRobotDataset::open(&out).unwrap();

    let bytes = std::fs::read(fixtures().join("rlds_tfds.expected.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("rlds_tfds.expected.json")).unwrap(),
    )
    .unwrap();
    let episodes = meta["episodes"].as_array().unwrap();
    assert_eq!(ds.episodes.len(), episodes.len());
    // (max, sum, count) of the JPEG camera's differences.
    let (mut accurate, mut fast) = ((0u8, 0u64, 0u64), (0u8, 0u64, 0u64));
    for (i, (ep, m)) in ds.episodes.iter().zip(episodes).enumerate() {
        let n = m["length"].as_u64().unwrap() as usize;
        assert_eq!(ep.length, n, "episode {i} length");
        let (from, to) = (ep.dataset_from_index, ep.dataset_to_index);
        for key in ["observation.state", "action"] {
            let w = f32s(&want.tensor(&format!("episode_{i}/{key}")).unwrap());
            let col = &ds.numeric[key];
            assert_eq!(
                &col.values[from * col.dim..to * col.dim],
                &w[..],
                "episode {i} {key}"
            );
        }
        // PNG exactly; JPEG against TensorFlow's accurate IDCT closely, and against TFDS's
        // default (TensorFlow's fast IDCT) within what the two IDCTs differ by.
        let png = want
            .tensor(&format!("episode_{i}/observation.images.image"))
            .unwrap();
        let got = ds
            .frames("observation.images.image", from, n, None)
            .unwrap();
        assert_eq!(got, png.data(), "episode {i}: PNG frames must be exact");
        let got = ds
            .frames("observation.images.wrist_image", from, n, None)
            .unwrap();
        for (suffix, stats) in [(".accurate", &mut accurate), ("", &mut fast)] {
            let w = want
                .tensor(&format!(
                    "episode_{i}/observation.images.wrist_image{suffix}"
                ))
                .unwrap();
            assert_eq!(got.len(), w.data().len(), "episode {i} wrist_image");
            for (a, b) in got.iter().zip(w.data()) {
                let d = a.abs_diff(*b);
                stats.0 = stats.0.max(d);
                stats.1 += u64::from(d);
                stats.2 += 1;
            }
        }
        let tasks: Vec<&str> = (from..to)
            .map(|j| act_data::sample::task_of(&ds, j).unwrap())
            .collect();
        let want_tasks: Vec<&str> = m["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t.as_str().unwrap())
            .collect();
        assert_eq!(tasks, want_tasks, "episode {i} tasks");
        // Timestamps from the fps.
        for (k, j) in (from..to).enumerate() {
            assert!((ds.timestamp[j] - k as f32 / 10.0).abs() < 1e-6);
        }
    }
    let mean = |s: (u8, u64, u64)| s.1 as f64 / s.2 as f64;
    eprintln!(
        "JPEG vs TensorFlow: accurate IDCT max {} mean {:.3}; fast IDCT (TFDS's) max {} mean {:.3}",
        accurate.0,
        mean(accurate),
        fast.0,
        mean(fast)
    );
    assert!(
        accurate.0 <= 3 && mean(accurate) <= 0.25,
        "JPEG vs the accurate IDCT: {accurate:?}"
    );
    assert!(
        fast.0 <= 16 && mean(fast) <= 3.0,
        "JPEG vs TFDS's fast IDCT: {fast:?}"
    );
    assert!(ds.stats.is_some(), "stats are written with the import");
    let card = std::fs::read_to_string(out.join("README.md")).unwrap();
    assert!(card.contains("act_rlds_fixture") && card.contains("Temporal audit"));
}

#[test]
fn lerobot_to_rlds_to_lerobot_returns_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixtures().join("v30_mixed");
    let rlds = tmp.path().join("rlds");
    let cfg = ExportConfig {
        image_format: ImageFormat::Png,
        // Small shards, so that several are written and read back in order.
        shard_bytes: 40_000,
        ..Default::default()
    };
    let r = export(&src, &rlds, &cfg).unwrap();
    assert!(r.shards.len() >= 2, "{} shards", r.shards.len());
    assert_eq!(r.name, "v30_mixed");
    let back = tmp.path().join("back");
    let ir = import(&rlds, &back, &png_import()).unwrap();
    let (a, b) = (
        LeRobotDataset::open(&src).unwrap(),
        LeRobotDataset::open(&back).unwrap(),
    );
    assert_eq!(ir.fps, a.fps());
    assert_eq!(a.episodes.len(), b.episodes.len());
    for (ea, eb) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!(ea.length, eb.length);
        let n = ea.length;
        for key in ["observation.state", "action"] {
            let (ca, cb) = (&a.numeric[key], &b.numeric[key]);
            assert_eq!(
                &ca.values[ea.dataset_from_index * ca.dim..ea.dataset_to_index * ca.dim],
                &cb.values[eb.dataset_from_index * cb.dim..eb.dataset_to_index * cb.dim],
                "{key}"
            );
        }
        for cam in a.camera_keys() {
            assert_eq!(
                a.frames(&cam, ea.dataset_from_index, n, None).unwrap(),
                b.frames(&cam, eb.dataset_from_index, n, None).unwrap(),
                "{cam}, episode {}",
                ea.episode_index
            );
        }
        for k in 0..n {
            assert_eq!(
                act_data::sample::task_of(&a, ea.dataset_from_index + k),
                act_data::sample::task_of(&b, eb.dataset_from_index + k)
            );
        }
    }
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rlds.join("metadata.json")).unwrap())
            .unwrap();
    assert_eq!(meta["fps"].as_f64(), Some(a.fps()));
    assert!(meta["normalization_stats"]["action"]["mean"].is_array());
}

/// Rewrites record `record` of the first shard of a copy of the fixture.
fn with_record(dir: &Path, record: usize, edit: impl Fn(&mut Example)) {
    let shard = dir.join("act_rlds_fixture-train.tfrecord-00000-of-00002");
    let records: Vec<Vec<u8>> = Records::open(&shard).unwrap().map(|r| r.unwrap()).collect();
    let mut out = Vec::new();
    for (i, r) in records.iter().enumerate() {
        let mut ex = Example::decode(r.as_slice()).unwrap();
        if i == record {
            edit(&mut ex);
        }
        write_record(&mut out, &ex.encode_to_vec()).unwrap();
    }
    std::fs::write(&shard, out).unwrap();
}

fn feature<'a>(ex: &'a mut Example, key: &str) -> &'a mut Kind {
    ex.features
        .as_mut()
        .unwrap()
        .feature
        .get_mut(key)
        .unwrap()
        .kind
        .as_mut()
        .unwrap()
}

fn import_err(dir: &Path) -> String {
    let out = dir.parent().unwrap().join("out");
    let e = import(dir, &out, &png_import()).unwrap_err().to_string();
    assert!(
        !out.exists(),
        "nothing is left at the destination on an error"
    );
    e
}

#[test]
fn bad_rlds_input_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let fresh = |name: &str| {
        let d = tmp.path().join(name).join("ds");
        copy_dir(&fixtures().join("rlds_tfds"), &d);
        d
    };
    let shard0 = "act_rlds_fixture-train.tfrecord-00000-of-00002";

    // A truncated shard.
    let d = fresh("truncated");
    let p = d.join(shard0);
    let len = std::fs::metadata(&p).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap()
        .set_len(len - 100)
        .unwrap();
    let e = import_err(&d);
    assert!(
        e.contains(shard0) && e.contains("record 1") && e.contains("truncated"),
        "{e}"
    );

    // A flipped byte: the CRC names the record.
    let d = fresh("crc");
    let p = d.join(shard0);
    let mut b = std::fs::read(&p).unwrap();
    let at = b.len() / 4;
    b[at] ^= 0x40;
    std::fs::write(&p, b).unwrap();
    let e = import_err(&d);
    assert!(
        e.contains(shard0) && e.contains("record 0") && e.contains("CRC"),
        "{e}"
    );

    // features.json that does not describe RLDS steps.
    let d = fresh("features");
    std::fs::write(
        d.join("features.json"),
        r#"{"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
            "featuresDict": {"features": {"image": {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
            "image": {"shape": {"dimensions": ["28", "28", "1"]}, "dtype": "uint8"}}}}}"#,
    )
    .unwrap();
    let e = import_err(&d);
    assert!(
        e.contains("features.json") && e.contains("no `steps`"),
        "{e}"
    );

    // A step feature whose shape changes: one value short.
    let d = fresh("shape");
    with_record(&d, 1, |ex| {
        if let Kind::FloatList(l) = feature(ex, "steps/action") {
            l.value.pop();
        }
    });
    let e = import_err(&d);
    assert!(
        e.contains(shard0) && e.contains("record 1 `steps/action`") && e.contains("values for"),
        "{e}"
    );

    // An image that does not decode.
    let d = fresh("image");
    with_record(&d, 0, |ex| {
        if let Kind::BytesList(l) = feature(ex, "steps/observation/image") {
            l.value[2] = b"\x89PNG not really".to_vec();
        }
    });
    let e = import_err(&d);
    assert!(
        e.contains("record 0 step 2 `steps/observation/image`") && e.contains("does not decode"),
        "{e}"
    );

    // A camera whose frame size changes.
    let d = fresh("size");
    with_record(&d, 0, |ex| {
        let small = image::RgbImage::new(16, 12);
        let mut png = Vec::new();
        small
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        if let Kind::BytesList(l) = feature(ex, "steps/observation/image") {
            l.value[1] = png;
        }
    });
    let e = import_err(&d);
    assert!(
        e.contains("step 1") && e.contains("12x16") && e.contains("24x32"),
        "{e}"
    );

    // is_first on a step other than the first.
    let d = fresh("flags");
    with_record(&d, 0, |ex| {
        *ex.features
            .as_mut()
            .unwrap()
            .feature
            .get_mut("steps/is_first")
            .unwrap() = Feature::ints(vec![1, 1, 0, 0]);
    });
    let e = import_err(&d);
    assert!(e.contains("steps/is_first") && e.contains("step 1"), "{e}");

    // No fps anywhere.
    let d = fresh("fps");
    std::fs::remove_file(d.join("metadata.json")).unwrap();
    let e = import_err(&d);
    assert!(e.contains("--fps"), "{e}");
}
