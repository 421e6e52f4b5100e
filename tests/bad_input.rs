//! Damaged datasets give errors that name the file and the field, never a panic or a silent pass.

use crate::common;

use std::path::Path;
use std::sync::Arc;

use act_data::LeRobotDataset;
use act_data::table::{read_parquet, write_parquet};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int64Type};
use arrow_array::{Array, ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use common::copy_fixture;

fn open_err(dir: &Path) -> String {
    match LeRobotDataset::open(dir) {
        Ok(_) => panic!("{} opened, but it is damaged", dir.display()),
        Err(e) => e.to_string(),
    }
}

/// Rewrites one column of a parquet file.
fn rewrite(path: &Path, column: &str, f: impl Fn(&ArrayRef) -> ArrayRef) {
    let batch = read_parquet(path).unwrap();
    let schema = batch.schema();
    let cols: Vec<ArrayRef> = schema
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(field, c)| {
            if field.name() == column {
                f(c)
            } else {
                c.clone()
            }
        })
        .collect();
    write_parquet(path, &RecordBatch::try_new(schema.clone(), cols).unwrap()).unwrap();
}

fn first_data_file(dir: &Path) -> std::path::PathBuf {
    dir.join("data/chunk-000/file-000.parquet")
}

#[test]
fn truncated_parquet_names_the_file() {
    let (_t, dir) = copy_fixture("v30_state");
    let f = first_data_file(&dir);
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let e = open_err(&dir);
    assert!(
        e.contains("file-000.parquet") && e.contains("parquet"),
        "{e}"
    );
}

#[test]
fn missing_info_json_names_the_file() {
    let (_t, dir) = copy_fixture("v30_state");
    std::fs::remove_file(dir.join("meta/info.json")).unwrap();
    let e = open_err(&dir);
    assert!(e.contains("meta/info.json"), "{e}");
}

#[test]
fn shape_disagreeing_with_info_json_names_file_and_field() {
    let (_t, dir) = copy_fixture("v30_state");
    let p = dir.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    info["features"]["action"]["shape"] = serde_json::json!([15]);
    std::fs::write(&p, serde_json::to_string(&info).unwrap()).unwrap();
    let e = open_err(&dir);
    assert!(
        e.contains("file-000.parquet") && e.contains("`action`") && e.contains("15"),
        "{e}"
    );
}

#[test]
fn nan_action_names_file_field_and_row() {
    let (_t, dir) = copy_fixture("v30_state");
    let f = first_data_file(&dir);
    rewrite(&f, "action", |c| {
        let l: &FixedSizeListArray = c.as_fixed_size_list();
        let mut v: Vec<f32> = l.values().as_primitive::<Float32Type>().values().to_vec();
        v[3 * 14 + 2] = f32::NAN;
        let field = match l.data_type() {
            arrow_schema::DataType::FixedSizeList(f, _) => f.clone(),
            _ => unreachable!(),
        };
        Arc::new(FixedSizeListArray::new(
            field,
            14,
            Arc::new(Float32Array::from(v)),
            None,
        ))
    });
    let e = open_err(&dir);
    assert!(
        e.contains("file-000.parquet")
            && e.contains("`action`")
            && e.contains("NaN")
            && e.contains("row 3"),
        "{e}"
    );
}

#[test]
fn non_monotonic_timestamps_name_episode_and_frame() {
    let (_t, dir) = copy_fixture("v30_state");
    let f = first_data_file(&dir);
    rewrite(&f, "timestamp", |c| {
        let mut v: Vec<f32> = c.as_primitive::<Float32Type>().values().to_vec();
        v.swap(4, 5);
        Arc::new(Float32Array::from(v))
    });
    let e = open_err(&dir);
    assert!(
        e.contains("file-000.parquet") && e.contains("`timestamp`") && e.contains("episode 0"),
        "{e}"
    );
}

#[test]
fn episode_pointing_past_the_data_names_the_episode_table() {
    let (_t, dir) = copy_fixture("v30_state");
    let f = dir.join("meta/episodes/chunk-000/file-000.parquet");
    let bump = |c: &ArrayRef| -> ArrayRef {
        let mut v: Vec<i64> = c.as_primitive::<Int64Type>().values().to_vec();
        let last = v.len() - 1;
        v[last] += 5;
        Arc::new(Int64Array::from(v))
    };
    rewrite(&f, "dataset_to_index", bump);
    rewrite(&f, "length", bump);
    let e = open_err(&dir);
    assert!(
        e.contains("meta/episodes") && e.contains("`dataset_to_index`") && e.contains("episode 1"),
        "{e}"
    );
}

#[test]
fn missing_stats_entry_is_an_error_not_a_pass_through() {
    let (_t, dir) = copy_fixture("v30_state");
    let p = dir.join("meta/stats.json");
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    stats.as_object_mut().unwrap().remove("action");
    std::fs::write(&p, serde_json::to_string(&stats).unwrap()).unwrap();
    let ds = LeRobotDataset::open(&dir).unwrap();
    let e = act_data::validate::check(&ds, "action", false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("stats.json") && e.contains("`action`"), "{e}");
    let stats = ds.stats.as_ref().unwrap();
    assert!(!stats.0.is_empty() && !stats.0.contains_key("action"));
}

/// Seeded mutations of every file of a real LeRobot dataset (meta JSON, the episode and task
/// tables, the frame parquet) and of an RLDS TFRecord shard, through opening, sampling and
/// importing: each gives a result or an error, never a panic.
#[test]
fn mutated_datasets_and_tfrecords_give_errors_not_panics() {
    use act_data::mutate::{Mutator, refused};
    let mut rng = Mutator::new(32);
    let files = [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ];
    let cfg = act_data::chunk::ChunkConfig {
        chunk_size: 10,
        n_obs_steps: 1,
    };
    let mut errors = 0;
    for k in 0..2500 {
        let (_tmp, dir) = copy_fixture("v30_state");
        let file = dir.join(files[k % files.len()]);
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, rng.mutate(&bytes)).unwrap();
        let r = refused(|| -> act_data::Result<()> {
            let ds = LeRobotDataset::open(&dir)?;
            let frames = act_data::sample::DirectFrames::new(&ds, None);
            for i in [0, ds.num_frames() / 2, ds.num_frames().saturating_sub(1)] {
                act_data::sample::build_sample(&ds, &frames, i, &cfg)?;
            }
            if ds.stats.is_some() {
                act_data::validate::check(&ds, "action", false)?;
            }
            Ok(())
        });
        match r {
            Ok(r) => errors += r as usize,
            Err(p) => panic!("{}, mutation {k}: panicked: {p}", files[k % files.len()]),
        }
    }
    assert!(errors > 250, "{errors} of 2500 refused");

    let shard = "act_rlds_fixture-train.tfrecord-00000-of-00002";
    let original = std::fs::read(common::fixtures().join("rlds_tfds").join(shard)).unwrap();
    let mut errors = 0;
    for k in 0..1000 {
        let (tmp, dir) = copy_fixture("rlds_tfds");
        std::fs::write(dir.join(shard), rng.mutate(&original)).unwrap();
        let cfg = act_data::rlds::ImportConfig {
            image_storage: act_data::writer::ImageStorage::Png,
            ..Default::default()
        };
        match refused(|| act_data::rlds::import(&dir, &tmp.path().join("out"), &cfg)) {
            Ok(r) => errors += r as usize,
            Err(p) => panic!("TFRecord mutation {k}: panicked: {p}"),
        }
    }
    assert!(errors > 100, "{errors} of 1000 refused");
}

/// Found by `cargo run -p act-data --example fuzz -- --seed 7`: its inputs 11055 (a frame
/// parquet) and 12881 (an episode table) made the parquet crate panic ("Decoder for dict should
/// have been set", "column start and length should not be negative"). Replayed here (a
/// mutation's draws do not depend on the input it mutates): both are errors naming the file.
#[test]
fn parquet_files_that_panic_the_reader_are_errors() {
    use act_data::mutate::{Mutator, no_panic};
    for (input, file) in [
        (11055, "data/chunk-000/file-000.parquet"),
        (12881, "meta/episodes/chunk-000/file-000.parquet"),
    ] {
        let (_tmp, dir) = copy_fixture("v30_state");
        let path = dir.join(file);
        let bytes = std::fs::read(&path).unwrap();
        let mut rng = Mutator::new(7);
        for _ in 0..input {
            rng.mutate(&bytes);
        }
        std::fs::write(&path, rng.mutate(&bytes)).unwrap();
        let e = no_panic(|| LeRobotDataset::open(&dir).map(|_| ()))
            .unwrap_or_else(|p| panic!("input {input}: panicked: {p}"))
            .expect_err("a corrupt parquet")
            .to_string();
        assert!(e.contains(file), "input {input}: {e}");
    }
}
