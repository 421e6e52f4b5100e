//! The playbook's normalization check, judged per dimension with the dataset's stored statistics.
//!
//! Failures (exit 1):
//! - the stored stats do not normalize the data: normalized mean not within 0.01 of 0, or std not
//!   within 0.05 of 1 (stale or wrong stats.json);
//! - NaN or inf values;
//! - a constant dimension (stored std below 1e-6), which the normalization would divide by ~0;
//! - outlier episodes: the values beyond 3σ of a dimension that misses the 99.7% screen are
//!   concentrated in a few episodes, and those reach far beyond the screen ([`outlier_episodes`]).
//!
//! The playbook's 3σ screen (99.7% of normalized values within [-3, 3]) is a screen for bad
//! demonstrations. When a dimension misses it but its tail is spread over most episodes (real
//! motion at consistent phases, as in scripted demonstrations), the dimension is reported as
//! heavy-tailed, with the frames where the tail sits, and passes. `strict` keeps the playbook's
//! literal rule: any dimension under 99.7% fails.

use std::path::Path;

use serde::Serialize;

use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};

pub const MEAN_TOL: f64 = 0.01;
pub const STD_TOL: f64 = 0.05;
pub const WITHIN_3: f64 = 0.997;
/// LeRobot's MEAN_STD normalization: (x - mean) / (std + eps).
pub const EPS: f64 = 1e-8;
/// Outlier rule A: more than half of a dimension's beyond-3σ values in at most this share of the
/// episodes (at least one episode).
pub const CONCENTRATED_SHARE: f64 = 0.10;
/// Outlier rule B: an episode whose own share of beyond-3σ frames is at least this many times the
/// median episode's, and at least [`EPISODE_MIN_SHARE`].
pub const EPISODE_RATIO: f64 = 5.0;
pub const EPISODE_MIN_SHARE: f64 = 0.02;
/// An episode singled out by rule A or B is an outlier only when its values reach this far
/// (|z| ≥ 4.5: a Gaussian tail of 20,000 frames holds about 0.14 such values). Sustained mild
/// excursions (3-4.5σ) in a few episodes are the extremes of real motion, as scripted
/// demonstrations whose object lies far to one side show.
pub const OUTLIER_Z: f64 = 4.5;

/// Where a dimension's values beyond 3σ sit.
#[derive(Debug, Clone, Serialize)]
pub struct Tail {
    /// The largest |z| of the dimension.
    pub max_abs_z: f64,
    /// Values beyond 3σ.
    pub count: usize,
    /// Episodes holding any of them, of all episodes.
    pub episodes_with_tail: usize,
    pub episodes: usize,
    /// The frame-index range (within episodes) holding the middle 80% of them.
    pub frames: [usize; 2],
    /// The episodes holding the most, with their counts (at most 5).
    pub top_episodes: Vec<(usize, usize)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct DimVerdict {
    pub dim: usize,
    pub name: Option<String>,
    pub mean: f64,
    pub std: f64,
    pub within_3: f64,
    pub pass: bool,
    /// Why it fails.
    pub reasons: Vec<String>,
    /// What it passes with (a heavy tail).
    pub warnings: Vec<String>,
    pub heavy_tailed: bool,
    /// Episode indices judged outliers on this dimension.
    pub outlier_episodes: Vec<usize>,
    pub tail: Option<Tail>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub feature: String,
    pub frames: usize,
    pub episodes: usize,
    pub strict: bool,
    pub dims: Vec<DimVerdict>,
    /// Every dimension's outlier episodes together (episode indices).
    pub outlier_episodes: Vec<usize>,
    pub pass: bool,
}

/// The episodes a dimension's tail singles out. `beyond[e]`, `frames[e]` and `max_z[e]` are
/// episode e's count of values beyond 3σ, its length and its largest |z|. Rule A: the fewest
/// episodes that hold more than half of the values, when they are at most
/// [`CONCENTRATED_SHARE`] of the episodes (at least one). Rule B: episodes whose share of frames
/// beyond 3σ is at least [`EPISODE_RATIO`] times the median episode's and at least
/// [`EPISODE_MIN_SHARE`], when they too are at most that share of the episodes. Of those, the
/// episodes reaching [`OUTLIER_Z`].
pub fn outlier_episodes(beyond: &[usize], frames: &[usize], max_z: &[f64]) -> Vec<usize> {
    let total: usize = beyond.iter().sum();
    if total == 0 {
        return Vec::new();
    }
    let limit = ((beyond.len() as f64 * CONCENTRATED_SHARE).floor() as usize).max(1);
    let mut order: Vec<usize> = (0..beyond.len()).collect();
    order.sort_by(|&a, &b| beyond[b].cmp(&beyond[a]).then(a.cmp(&b)));
    let mut rule_a = Vec::new();
    let mut acc = 0;
    for &e in &order {
        acc += beyond[e];
        rule_a.push(e);
        if 2 * acc > total {
            break;
        }
    }
    if rule_a.len() > limit {
        rule_a.clear();
    }
    let shares: Vec<f64> = beyond
        .iter()
        .zip(frames)
        .map(|(&b, &n)| b as f64 / n.max(1) as f64)
        .collect();
    let mut sorted = shares.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let mut rule_b: Vec<usize> = (0..shares.len())
        .filter(|&e| shares[e] >= EPISODE_MIN_SHARE && shares[e] >= EPISODE_RATIO * median)
        .collect();
    if rule_b.len() > limit {
        rule_b.clear();
    }
    let mut out: Vec<usize> = rule_a
        .into_iter()
        .chain(rule_b)
        .filter(|&e| max_z[e] >= OUTLIER_Z)
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Checks feature `key` (normally `action`) against the stored stats.
pub fn check(ds: &LeRobotDataset, key: &str, strict: bool) -> Result<Report> {
    let stats_path = ds.root.join("meta/stats.json");
    let stats = ds.stats.as_ref().ok_or_else(|| {
        DataError::field(
            &stats_path,
            key,
            "no stats.json; run `act-data stats --write` first",
        )
    })?;
    let s = stats.require(key, &stats_path)?;
    let col = ds.numeric_feature(key)?;
    if s.mean.len() != col.dim || s.std.len() != col.dim {
        return Err(DataError::field(
            &stats_path,
            format!("{key}.mean"),
            format!(
                "has {} values, the feature has {} dimensions",
                s.mean.len(),
                col.dim
            ),
        ));
    }
    let names = dim_names(&ds.info.features[key].names);
    let n = ds.num_frames();
    let lengths: Vec<usize> = ds.episodes.iter().map(|e| e.length).collect();
    let mut dims = Vec::with_capacity(col.dim);
    for d in 0..col.dim {
        // One pass by episode: the normalized values, the non-finite ones, and where the values
        // beyond 3σ sit.
        let mut reasons = Vec::new();
        let mut z = Vec::with_capacity(n);
        let (mut bad, mut first_bad) = (0usize, None);
        let mut beyond = vec![0usize; ds.episodes.len()];
        let mut max_z = vec![0f64; ds.episodes.len()];
        let mut at_frames = Vec::new();
        for (e, ep) in ds.episodes.iter().enumerate() {
            for i in ep.dataset_from_index..ep.dataset_to_index {
                let x = col.values[i * col.dim + d] as f64;
                let frame = i - ep.dataset_from_index;
                if !x.is_finite() {
                    bad += 1;
                    first_bad.get_or_insert((ep.episode_index, frame));
                    continue;
                }
                let v = (x - s.mean[d]) / (s.std[d] + EPS);
                z.push(v);
                max_z[e] = max_z[e].max(v.abs());
                if v.abs() > 3.0 {
                    beyond[e] += 1;
                    at_frames.push(frame);
                }
            }
        }
        if let Some((e, f)) = first_bad {
            reasons.push(format!(
                "{bad} values are NaN or inf (the first at frame {f} of episode {e})"
            ));
        }
        let m = z.len().max(1) as f64;
        let mean = z.iter().sum::<f64>() / m;
        let std = (z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / m).sqrt();
        let within_3 = z.iter().filter(|x| x.abs() <= 3.0).count() as f64 / m;
        if s.std[d] < 1e-6 {
            reasons.push(format!("constant dimension (stored std {:.2e})", s.std[d]));
        }
        if mean.abs() > MEAN_TOL {
            reasons.push(format!(
                "mean {mean:+.4} is more than {MEAN_TOL} from 0: stale or wrong stats"
            ));
        }
        if (std - 1.0).abs() > STD_TOL {
            reasons.push(format!(
                "std {std:.4} is more than {STD_TOL} from 1: stale or wrong stats"
            ));
        }
        let tail = (!at_frames.is_empty()).then(|| {
            at_frames.sort_unstable();
            let q = |p: f64| at_frames[((at_frames.len() - 1) as f64 * p).round() as usize];
            let mut top: Vec<(usize, usize)> = beyond
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(e, c)| (ds.episodes[e].episode_index, *c))
                .collect();
            top.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            top.truncate(5);
            Tail {
                max_abs_z: max_z.iter().copied().fold(0.0, f64::max),
                count: at_frames.len(),
                episodes_with_tail: beyond.iter().filter(|c| **c > 0).count(),
                episodes: beyond.len(),
                frames: [q(0.1), q(0.9)],
                top_episodes: top,
            }
        });
        let screened = within_3 < WITHIN_3;
        let mut warnings = Vec::new();
        let mut outliers = Vec::new();
        let mut heavy_tailed = false;
        if screened {
            let screen = format!(
                "{:.2}% within [-3, 3], the playbook's screen asks {:.1}%",
                within_3 * 100.0,
                WITHIN_3 * 100.0
            );
            outliers = outlier_episodes(&beyond, &lengths, &max_z)
                .into_iter()
                .map(|e| ds.episodes[e].episode_index)
                .collect();
            if strict {
                reasons.push(screen);
            } else if !outliers.is_empty() {
                reasons.push(format!(
                    "{screen}; the tail is concentrated in outlier episodes {outliers:?}"
                ));
            } else if let Some(t) = &tail {
                heavy_tailed = true;
                warnings.push(format!(
                    "heavy-tailed: {screen}; the values beyond 3σ (at most {:.1}σ) sit in {} of {} episodes, at frames {}-{} (kept as real motion)",
                    t.max_abs_z, t.episodes_with_tail, t.episodes, t.frames[0], t.frames[1]
                ));
            }
        }
        dims.push(DimVerdict {
            dim: d,
            name: names.get(d).cloned(),
            mean,
            std,
            within_3,
            pass: reasons.is_empty(),
            reasons,
            warnings,
            heavy_tailed,
            outlier_episodes: if strict { Vec::new() } else { outliers },
            tail,
        });
    }
    let mut outlier_episodes: Vec<usize> = dims
        .iter()
        .flat_map(|d| d.outlier_episodes.iter().copied())
        .collect();
    outlier_episodes.sort_unstable();
    outlier_episodes.dedup();
    let pass = dims.iter().all(|d| d.pass);
    Ok(Report {
        feature: key.to_string(),
        frames: n,
        episodes: ds.episodes.len(),
        strict,
        dims,
        outlier_episodes,
        pass,
    })
}

/// What `validate --fix` does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fix {
    /// Leave out the report's outlier episodes.
    RejectOutliers,
    /// Clip the feature's normalized values to [-k, k] (in the stored stats' units).
    Clip(f64),
}

#[derive(Debug, Clone, Serialize)]
pub struct FixReport {
    pub output: std::path::PathBuf,
    pub episodes_written: usize,
    pub rejected_episodes: Vec<usize>,
    pub clipped_values: usize,
    pub note: String,
}

/// Writes a new dataset at `out` from `ds` with `fix` applied to feature `key` (its stats and
/// dataset card written afresh, the card recording what was done).
pub fn fix(ds: &LeRobotDataset, report: &Report, fix: Fix, out: &Path) -> Result<FixReport> {
    let key = &report.feature;
    let stats_path = ds.root.join("meta/stats.json");
    let stats = ds
        .stats
        .as_ref()
        .ok_or_else(|| DataError::field(&stats_path, key, "no stats.json"))?;
    let s = stats.require(key, &stats_path)?;
    let (rejected, clip) = match fix {
        Fix::RejectOutliers => (report.outlier_episodes.clone(), None),
        Fix::Clip(k) if k.is_finite() && k > 0.0 => (Vec::new(), Some(k)),
        Fix::Clip(k) => {
            return Err(DataError::Invalid(format!(
                "--clip {k}: expected a positive number of σ"
            )));
        }
    };
    let note = match fix {
        Fix::RejectOutliers => format!(
            "`act-data validate --fix --reject-outliers` on {}: left out episodes {rejected:?} (outliers on `{key}`).",
            ds.root.display()
        ),
        Fix::Clip(k) => format!(
            "`act-data validate --fix --clip {k}` on {}: `{key}` clipped to ±{k}σ of the source's stored statistics.",
            ds.root.display()
        ),
    };
    let mut wc = crate::writer::WriterConfig::new(ds.fps(), crate::repair::writer_features(ds));
    wc.robot_type = ds.info.robot_type.clone();
    wc.image_storage = crate::repair::image_storage(ds);
    wc.notes.push(note.clone());
    let mut writer = crate::writer::DatasetWriter::create(out, wc)?;
    let mut written = 0;
    let mut clipped = 0;
    let bar = crate::progress::bar(ds.episodes.len() as u64, "episodes", "writing");
    for (e, ep) in ds.episodes.iter().enumerate() {
        bar.inc(1);
        if rejected.contains(&ep.episode_index) {
            continue;
        }
        let mut data = crate::repair::copy_episode(ds, e)?;
        if let (Some(k), Some(v)) = (clip, data.numeric.get_mut(key.as_str())) {
            let dim = s.mean.len();
            for (j, x) in v.iter_mut().enumerate() {
                let (mean, sd) = (s.mean[j % dim], s.std[j % dim] + EPS);
                let lo = (mean - k * sd) as f32;
                let hi = (mean + k * sd) as f32;
                if *x < lo || *x > hi {
                    *x = x.clamp(lo, hi);
                    clipped += 1;
                }
            }
        }
        writer.add_episode(data)?;
        written += 1;
    }
    bar.finish_and_clear();
    if written == 0 {
        return Err(DataError::Invalid(format!(
            "every episode of {} would be left out; nothing to write",
            ds.root.display()
        )));
    }
    let output = writer.finish()?;
    Ok(FixReport {
        output,
        episodes_written: written,
        rejected_episodes: rejected,
        clipped_values: clipped,
        note,
    })
}

/// Per-dimension names from info.json's `names` (a list, or {"motors": [...]}).
pub fn dim_names(v: &serde_json::Value) -> Vec<String> {
    let list = match v {
        serde_json::Value::Array(a) => Some(a),
        serde_json::Value::Object(o) => o.values().next().and_then(|x| x.as_array()),
        _ => None,
    };
    list.map(|a| {
        a.iter()
            .map(|x| x.as_str().unwrap_or("").to_string())
            .collect()
    })
    .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concentrated_tails_name_their_episodes_and_spread_tails_none() {
        // Two of 30 episodes hold nearly all of the tail.
        let mut beyond = vec![0usize; 30];
        beyond[3] = 40;
        beyond[17] = 35;
        beyond[8] = 1;
        let mut z = vec![2.5; 30];
        (z[3], z[17], z[8]) = (9.0, 8.0, 3.2);
        assert_eq!(outlier_episodes(&beyond, &[400; 30], &z), vec![3, 17]);
        // The same concentration of mild excursions (at most 3.8σ): the extremes of real motion.
        let mild = vec![3.8; 30];
        assert!(outlier_episodes(&beyond, &[400; 30], &mild).is_empty());
        // Every episode has the same short excursion: no outlier.
        assert!(outlier_episodes(&[15; 50], &[400; 50], &[6.0; 50]).is_empty());
        // One episode with five times the others' share.
        let mut b = vec![4usize; 20];
        b[6] = 60;
        assert_eq!(outlier_episodes(&b, &[400; 20], &[5.0; 20]), vec![6]);
        // A fifth of the episodes sharing a tail is a mode of the data, not outliers.
        let mut b = vec![0usize; 50];
        for e in 0..10 {
            b[e * 5] = 30;
        }
        assert!(outlier_episodes(&b, &[400; 50], &[6.0; 50]).is_empty());
        assert!(outlier_episodes(&[0; 5], &[10; 5], &[0.0; 5]).is_empty());
    }
}
