//! Statistics against the ones the lerobot package stored in the fixtures' meta/stats.json.
//!
//! Moments (mean, std) agree to 1e-5 relative where LeRobot saw the same data: every numeric
//! feature; for `image` cameras (PNG is lossless) the std to 1e-3, LeRobot's own float32 error. For video cameras LeRobot computed its stats from
//! the raw frames before encoding, act-data from the decoded video, so those agree to codec error.
//! Quantiles: act-data's are exact global quantiles; LeRobot's are per-episode histogram quantiles
//! averaged over episodes, which is not a global quantile, so the two differ and only their keys and
//! ordering are checked.

use crate::common;

use act_data::stats::{DatasetStats, FeatureStats};
use act_data::{Dtype, LeRobotDataset};
use common::fixtures;

fn close(a: f64, b: f64, rel: f64, abs: f64) -> bool {
    (a - b).abs() <= abs.max(rel * a.abs().max(b.abs()))
}

fn compare(dir: &str) {
    let ds = LeRobotDataset::open(fixtures().join(dir)).unwrap();
    let theirs: DatasetStats = ds.stats.clone().expect("lerobot wrote stats.json");
    let ours = act_data::cli::compute_stats(&ds).unwrap();
    for (key, t) in &theirs.0 {
        let o: &FeatureStats = ours
            .0
            .get(key)
            .unwrap_or_else(|| panic!("{dir}: no stats for `{key}`"));
        let dtype = ds.info.features[key].dtype;
        let (rel, abs) = match dtype {
            Dtype::Video => (2e-2, 2e-2),
            // LeRobot's image std is E[x^2] - E[x]^2 in float32 per episode, and loses up to 1.2e-4
            // (absolute, in [0, 1] units) on the fixture's wrist camera; numpy in float64 agrees
            // with act-data to 1e-15. Images get 1e-5 relative on the mean and 1e-3 absolute on
            // the std.
            Dtype::Image => (1e-5, 1e-3),
            _ => (1e-5, 1e-6),
        };
        assert_eq!(o.shape, t.shape, "{dir} `{key}` shape");
        assert_eq!(o.count, t.count, "{dir} `{key}` count");
        for (name, a, b) in [
            ("mean", &o.mean, &t.mean),
            ("std", &o.std, &t.std),
            ("min", &o.min, &t.min),
            ("max", &o.max, &t.max),
        ] {
            let (rel, abs) = if dtype == Dtype::Image && name != "std" {
                (1e-5, 1e-6)
            } else {
                (rel, abs)
            };
            for (d, (x, y)) in a.iter().zip(b).enumerate() {
                // Codec error concentrates at edges, so a video's extremes are not comparable.
                if dtype == Dtype::Video && (name == "min" || name == "max") {
                    continue;
                }
                assert!(
                    close(*x, *y, rel, abs),
                    "{dir} `{key}`.{name}[{d}]: act-data {x}, lerobot {y}"
                );
            }
        }
        // Quantiles: exact global ones, ordered and inside [min, max]. LeRobot's differ by design
        // (per-episode histogram quantiles averaged over episodes), so only their presence is
        // checked against it.
        assert_eq!(
            o.quantiles.keys().collect::<Vec<_>>(),
            t.quantiles.keys().collect::<Vec<_>>(),
            "{dir} `{key}` quantile keys"
        );
        for d in 0..o.mean.len() {
            let qs: Vec<f64> = ["q01", "q10", "q50", "q90", "q99"]
                .iter()
                .map(|q| o.quantiles[*q][d])
                .collect();
            assert!(
                qs.windows(2).all(|w| w[0] <= w[1]) && o.min[d] <= qs[0] && qs[4] <= o.max[d],
                "{dir} `{key}`[{d}] quantiles {qs:?}"
            );
        }
    }
}

#[test]
fn stats_match_lerobot_v30_mixed() {
    compare("v30_mixed");
}

#[test]
fn stats_match_lerobot_state_only() {
    compare("v30_state");
}

#[test]
fn stats_match_lerobot_after_v21_conversion() {
    compare("v21_video_v30");
}
