//! `act-data validate` on datasets written by the real writer: clean data passes; two injected
//! outlier episodes are named and fail, and `--fix --reject-outliers` writes a copy that passes;
//! the scripted-demonstration pattern (every episode's short excursion at the same phase) passes
//! with a heavy-tail warning and fails under `--strict`; `--clip` bounds the values; NaN and stale
//! stats fail.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use act_data::writer::{DatasetWriter, EpisodeData, WriterConfig};
use act_data::{Dtype, Feature};

const DIM: usize = 6;
const LEN: usize = 120;

/// Episodes of smooth 6-D actions. `spike(e, t, d)` adds to action d at frame t of episode e.
fn write(dir: &Path, episodes: usize, spike: impl Fn(usize, usize, usize) -> f32) {
    let mut features = indexmap::IndexMap::new();
    features.insert(
        "observation.state".to_string(),
        Feature::new(Dtype::Float32, &[DIM]),
    );
    features.insert("action".to_string(), Feature::new(Dtype::Float32, &[DIM]));
    let mut w = DatasetWriter::create(dir, WriterConfig::new(50.0, features)).unwrap();
    for e in 0..episodes {
        let mut action = Vec::with_capacity(LEN * DIM);
        for t in 0..LEN {
            for d in 0..DIM {
                let phase =
                    t as f32 / LEN as f32 * std::f32::consts::TAU + d as f32 + e as f32 * 0.37;
                // Dimension 4 is a nearly still joint, as a forearm roll is.
                let amplitude = if d == 4 { 0.05 } else { 1.0 + 0.1 * d as f32 };
                action.push(phase.sin() * amplitude + spike(e, t, d));
            }
        }
        let state = action.clone();
        w.add_episode(EpisodeData {
            tasks: vec!["move".into(); LEN],
            numeric: BTreeMap::from([
                ("observation.state".into(), state),
                ("action".into(), action),
            ]),
            images: BTreeMap::new(),
            timestamps: None,
        })
        .unwrap();
    }
    w.finish().unwrap();
}

fn validate(dir: &Path, extra: &[&str]) -> (bool, serde_json::Value) {
    let out = Command::new(env!("CARGO_BIN_EXE_act-data"))
        .arg("validate")
        .arg(dir)
        .args(extra)
        .arg("--json")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stderr));
    });
    (out.status.success(), v)
}

#[test]
fn clean_data_passes() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("clean");
    write(&d, 30, |_, _, _| 0.0);
    let (ok, v) = validate(&d, &[]);
    assert!(ok, "{v:#}");
    assert_eq!(v["outlier_episodes"], serde_json::json!([]));
}

#[test]
fn outlier_episodes_are_named_and_rejected() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("outliers");
    // Episodes 3 and 17 jump far off on dimensions 0 and 1 for a third of their frames.
    write(&d, 30, |e, t, dim| {
        if (e == 3 || e == 17) && dim < 2 && (30..70).contains(&t) {
            12.0
        } else {
            0.0
        }
    });
    let (ok, v) = validate(&d, &[]);
    assert!(!ok);
    assert_eq!(v["outlier_episodes"], serde_json::json!([3, 17]), "{v:#}");
    let text = Command::new(env!("CARGO_BIN_EXE_act-data"))
        .arg("validate")
        .arg(&d)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("outlier episodes: [3, 17]") && text.contains("--reject-outliers"),
        "{text}"
    );

    let fixed = tmp.path().join("fixed");
    let (ok, v) = validate(&d, &["--fix", fixed.to_str().unwrap(), "--reject-outliers"]);
    assert!(ok, "{v:#}");
    assert_eq!(v["fix"]["rejected_episodes"], serde_json::json!([3, 17]));
    assert_eq!(v["fix"]["episodes_written"], 28);
    let (ok, v) = validate(&fixed, &[]);
    assert!(ok, "the copy passes: {v:#}");
    let card = std::fs::read_to_string(fixed.join("README.md")).unwrap();
    assert!(card.contains("left out episodes [3, 17]"), "{card}");
}

/// Every episode has the same short excursion of its nearly still dimension 4 at frames 31-38,
/// as the scripted demonstrations' forearm roll does.
fn scripted(dir: &Path) {
    write(dir, 40, |_, t, dim| {
        if dim == 4 && (31..=38).contains(&t) {
            1.0
        } else {
            0.0
        }
    });
}

#[test]
fn a_tail_spread_over_every_episode_warns_and_passes_unless_strict() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("scripted");
    scripted(&d);
    let (ok, v) = validate(&d, &[]);
    assert!(ok, "{v:#}");
    let dim = &v["dims"][4];
    assert!(dim["within_3"].as_f64().unwrap() < 0.997, "{dim:#}");
    assert_eq!(dim["heavy_tailed"], true);
    assert_eq!(dim["tail"]["episodes_with_tail"], 40);
    let f = &dim["tail"]["frames"];
    assert!(
        f[0].as_u64().unwrap() >= 31 && f[1].as_u64().unwrap() <= 38,
        "{f}"
    );
    let (ok, v) = validate(&d, &["--strict"]);
    assert!(!ok);
    assert_eq!(v["dims"][4]["pass"], false);

    // --clip 3 bounds every value to ±3σ of the source's stats.
    let clipped = tmp.path().join("clipped");
    let (_, v) = validate(&d, &["--fix", clipped.to_str().unwrap(), "--clip", "3"]);
    assert!(v["fix"]["clipped_values"].as_u64().unwrap() > 0, "{v:#}");
    let card = std::fs::read_to_string(clipped.join("README.md")).unwrap();
    assert!(card.contains("clipped to ±3σ"), "{card}");
}

#[test]
fn nan_and_stale_stats_fail() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("nan");
    write(&d, 10, |_, _, _| 0.0);
    // act-rs's writer refuses NaN; a dataset from elsewhere can hold one.
    let mut ds = act_data::LeRobotDataset::open(&d).unwrap();
    let from = ds.episodes[2].dataset_from_index;
    ds.numeric.get_mut("action").unwrap().values[(from + 7) * DIM + 1] = f32::NAN;
    let r = act_data::validate::check(&ds, "action", false).unwrap();
    assert!(!r.pass);
    let reasons = r.dims[1].reasons.join("; ");
    assert!(
        reasons.contains("NaN or inf") && reasons.contains("frame 7 of episode 2"),
        "{reasons}"
    );

    let d = tmp.path().join("stale");
    write(&d, 10, |_, _, _| 0.0);
    let p = d.join("meta/stats.json");
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    stats["action"]["mean"][0] = serde_json::json!(0.5);
    std::fs::write(&p, stats.to_string()).unwrap();
    let (ok, v) = validate(&d, &[]);
    assert!(!ok);
    assert!(
        v["dims"][0]["reasons"].to_string().contains("stale"),
        "{v:#}"
    );
}

/// The contaminations validate exists to catch, each judged without the statistics the bad
/// episodes inflate: every bad episode is named, and `--reject-outliers` leaves out exactly
/// those.
#[test]
fn every_bad_episode_is_named_even_when_it_inflates_the_stats() {
    let tmp = tempfile::tempdir().unwrap();
    type Case = (
        &'static str,
        usize,
        fn(usize, usize, usize) -> f32,
        Vec<usize>,
    );
    let cases: [Case; 4] = [
        // One episode of 30 offset by +9 on dimension 0 (about 13 times its spread).
        (
            "one_of_30",
            30,
            |e, _, d| if e == 12 && d == 0 { 9.0 } else { 0.0 },
            vec![12],
        ),
        // Two of 20: enough to inflate the std they would be judged by to 3.5σ.
        (
            "two_of_20",
            20,
            |e, _, d| {
                if (e == 5 || e == 14) && d == 0 {
                    9.0
                } else {
                    0.0
                }
            },
            vec![5, 14],
        ),
        // Three of 24 drifting the same way (a sensor walking off).
        (
            "three_drift_of_24",
            24,
            |e, t, d| {
                if [2, 9, 19].contains(&e) && d == 1 {
                    t as f32 * 0.1
                } else {
                    0.0
                }
            },
            vec![2, 9, 19],
        ),
        // A heavy tail every episode shares at the same phase, its amplitude varying.
        (
            "shared_tail",
            40,
            |e, t, d| {
                if d == 4 && (31..=38).contains(&t) {
                    0.6 + 0.1 * (e % 9) as f32
                } else {
                    0.0
                }
            },
            vec![],
        ),
    ];
    for (name, n, spike, want) in cases {
        let d = tmp.path().join(name);
        write(&d, n, spike);
        let (ok, v) = validate(&d, &[]);
        assert_eq!(
            v["outlier_episodes"],
            serde_json::json!(want),
            "{name}: {v:#}"
        );
        assert_eq!(ok, want.is_empty(), "{name}");
        if want.is_empty() {
            continue;
        }
        let fixed = tmp.path().join(format!("{name}_fixed"));
        let (_, v) = validate(&d, &["--fix", fixed.to_str().unwrap(), "--reject-outliers"]);
        assert_eq!(
            v["fix"]["rejected_episodes"],
            serde_json::json!(want),
            "{name}"
        );
        assert_eq!(v["fix"]["episodes_written"], n - want.len());
        let (ok, v) = validate(&fixed, &[]);
        assert!(ok, "{name}: the copy passes: {v:#}");
    }
}
