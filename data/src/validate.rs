//! The playbook's normalization check, judged per dimension with the dataset's stored statistics.
//!
//! Failures (exit 1):
//! - the stored stats do not normalize the data: normalized mean not within 0.01 of 0, or std not
//!   within 0.05 of 1 (stale or wrong stats.json);
//! - NaN or inf values;
//! - a constant dimension (stored std below 1e-6), which the normalization would divide by ~0;
//! - outlier episodes: on some dimension, an episode's minimum, 10th percentile, median, 90th
//!   percentile or maximum is set apart from the other episodes' by a gap of [`OUTLIER_GAP`]
//!   spreads ([`episode_deviations`]). Episodes are judged against each other, so bad episodes
//!   do not hide by inflating the statistics they are judged by, and every one of them is named
//!   (up to a fifth of the episodes: beyond that they are a mode of the data).
//!
//! The playbook's 3σ screen (99.7% of normalized values within [-3, 3]) is a screen for bad
//! demonstrations. When a dimension misses it but no episode stands apart (real motion at
//! consistent phases, as in scripted demonstrations), the dimension is reported as heavy-tailed,
//! with the frames where the tail sits, and passes. `strict` keeps the playbook's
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
/// An episode is an outlier on a dimension when, for one of its [`QUANTILES`], it belongs to a
/// small group of episodes (at most [`MAX_OUTLIER_SHARE`] of them, at either end) separated from
/// all the others by a gap of this many spreads. The spread is that of the quantile across the
/// episodes (1.4826 times its median absolute deviation), and at least [`MIN_SPREAD`] of the
/// dimension's own. A gap, not a distance from the mean: bad episodes cannot hide by inflating
/// the statistics they are judged by, and real motion that varies from episode to episode (a
/// waist turned further for a cube further away) is a continuum with no gap in it.
pub const OUTLIER_GAP: f64 = 4.0;
/// The spread a gap is measured in is never below this share of the dimension's own (1.4826 MAD
/// over all frames, or the standard deviation where most frames sit at one value): where every
/// episode is alike, natural differences would otherwise be infinitely far apart.
pub const MIN_SPREAD: f64 = 0.5;
/// The episode summaries compared: min, 10th percentile, median, 90th percentile, max. The
/// median catches an offset or a drift, the tails and the extremes an excursion or a glitch.
pub const QUANTILES: [f64; 5] = [0.0, 0.1, 0.5, 0.9, 1.0];
/// A group larger than this share of the episodes is a mode of the data (a second way of doing
/// the task), not outliers.
pub const MAX_OUTLIER_SHARE: f64 = 0.2;
/// Fewer episodes than this cannot be judged against each other.
pub const MIN_EPISODES: usize = 5;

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
    /// How far the farthest episode stands apart from the others: the gap, in spreads
    /// ([`episode_deviations`]; an outlier from [`OUTLIER_GAP`]).
    pub episode_deviation: f64,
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

/// The quantile `q` of sorted values (linear between ranks).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = (sorted.len() - 1) as f64 * q;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    quantile(&s, 0.5)
}

/// 1.4826 times the median absolute deviation from the median: the standard deviation for
/// Gaussian data, unmoved by a minority of outliers.
fn robust_spread(v: &[f64]) -> f64 {
    let m = median(v);
    let dev: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
    1.4826 * median(&dev)
}

/// How far each episode stands apart from the others on one dimension: the widest gap, in
/// spreads, that separates it (within a small group at either end) from the rest, over the
/// [`QUANTILES`] (0 for episodes inside the bulk, without values, or when there are fewer than
/// [`MIN_EPISODES`]). `episodes[e]` holds episode e's sorted finite values; `spread` is the
/// dimension's own spread over all frames.
pub fn episode_deviations(episodes: &[Vec<f64>], spread: f64) -> Vec<f64> {
    let mut far = vec![0f64; episodes.len()];
    let judged: Vec<usize> = (0..episodes.len())
        .filter(|&e| !episodes[e].is_empty())
        .collect();
    let n = judged.len();
    if n < MIN_EPISODES {
        return far;
    }
    let max_group = ((n as f64 * MAX_OUTLIER_SHARE).floor() as usize).max(1);
    for q in QUANTILES {
        let at: Vec<f64> = judged.iter().map(|&e| quantile(&episodes[e], q)).collect();
        let scale = robust_spread(&at).max(MIN_SPREAD * spread).max(1e-12);
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| at[a].total_cmp(&at[b]));
        // The k episodes at the top (and at the bottom), against the gap to the next one.
        for k in 1..=max_group {
            let top_gap = (at[order[n - k]] - at[order[n - k - 1]]) / scale;
            for &i in &order[n - k..] {
                far[judged[i]] = far[judged[i]].max(top_gap);
            }
            let bottom_gap = (at[order[k]] - at[order[k - 1]]) / scale;
            for &i in &order[..k] {
                far[judged[i]] = far[judged[i]].max(bottom_gap);
            }
        }
    }
    far
}

/// The episodes at least [`OUTLIER_GAP`] apart from the others (by [`episode_deviations`]).
pub fn outlier_episodes(far: &[f64]) -> Vec<usize> {
    (0..far.len()).filter(|&e| far[e] >= OUTLIER_GAP).collect()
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
    let mut dims = Vec::with_capacity(col.dim);
    for d in 0..col.dim {
        // One pass by episode: the normalized values, the non-finite ones, and where the values
        // beyond 3σ sit.
        let mut reasons = Vec::new();
        let mut z = Vec::with_capacity(n);
        let (mut bad, mut first_bad) = (0usize, None);
        let mut beyond = vec![0usize; ds.episodes.len()];
        let mut max_z = vec![0f64; ds.episodes.len()];
        let mut per_episode: Vec<Vec<f64>> = vec![Vec::new(); ds.episodes.len()];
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
                per_episode[e].push(x);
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
        // Every episode against the others, on every dimension.
        for v in &mut per_episode {
            v.sort_by(f64::total_cmp);
        }
        let all: Vec<f64> = per_episode.iter().flatten().copied().collect();
        let far = if all.is_empty() {
            vec![0.0; per_episode.len()]
        } else {
            let std = {
                let m = all.iter().sum::<f64>() / all.len() as f64;
                (all.iter().map(|x| (x - m).powi(2)).sum::<f64>() / all.len() as f64).sqrt()
            };
            // The robust spread, unless most frames sit at one value (a joint at rest):
            // then the standard deviation.
            let mad = robust_spread(&all);
            episode_deviations(&per_episode, if mad >= 0.1 * std { mad } else { std })
        };
        let outliers: Vec<usize> = outlier_episodes(&far)
            .into_iter()
            .map(|e| ds.episodes[e].episode_index)
            .collect();
        let worst = far.iter().copied().fold(0.0, f64::max);
        if !strict && !outliers.is_empty() {
            reasons.push(format!(
                "outlier episodes {outliers:?}: a gap of up to {worst:.1} spreads separates them from the other episodes (the rule: {OUTLIER_GAP})"
            ));
        }
        let screened = within_3 < WITHIN_3;
        let mut warnings = Vec::new();
        let mut heavy_tailed = false;
        if screened {
            let screen = format!(
                "{:.2}% within [-3, 3], the playbook's screen asks {:.1}%",
                within_3 * 100.0,
                WITHIN_3 * 100.0
            );
            if strict {
                reasons.push(screen);
            } else if !outliers.is_empty() {
                // Said above.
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
            episode_deviation: worst,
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

    /// 30 episodes of the same noisy motion (values in about [-1, 1]); `edit` changes some.
    fn episodes(edit: impl Fn(usize, usize, f64) -> f64) -> Vec<Vec<f64>> {
        (0..30)
            .map(|e| {
                let mut v: Vec<f64> = (0..100)
                    .map(|t| {
                        let x = (t as f64 * 0.063 + e as f64 * 0.37).sin()
                            + 0.05 * ((t * 7 + e * 13) % 11) as f64;
                        edit(e, t, x)
                    })
                    .collect();
                v.sort_by(f64::total_cmp);
                v
            })
            .collect()
    }

    fn judge(eps: &[Vec<f64>]) -> Vec<usize> {
        let all: Vec<f64> = eps.iter().flatten().copied().collect();
        outlier_episodes(&episode_deviations(eps, robust_spread(&all)))
    }

    #[test]
    fn episodes_are_judged_against_each_other() {
        assert!(judge(&episodes(|_, _, x| x)).is_empty());
        // Offsets, a drift and a brief excursion stand apart, however many of them there are
        // up to a fifth of the episodes.
        let offset = |bad: &'static [usize]| {
            move |e: usize, _: usize, x: f64| if bad.contains(&e) { x + 9.0 } else { x }
        };
        assert_eq!(judge(&episodes(offset(&[4]))), vec![4]);
        assert_eq!(judge(&episodes(offset(&[4, 11]))), vec![4, 11]);
        assert_eq!(
            judge(&episodes(offset(&[2, 9, 20, 21, 27]))),
            vec![2, 9, 20, 21, 27]
        );
        let drift = |e: usize, t: usize, x: f64| if e % 10 == 3 { x + 0.08 * t as f64 } else { x };
        assert_eq!(judge(&episodes(drift)), vec![3, 13, 23]);
        let glitch = |e: usize, t: usize, x: f64| if e == 7 && t == 50 { 40.0 } else { x };
        assert_eq!(judge(&episodes(glitch)), vec![7]);
        // The same excursion in every episode, at amplitudes that vary from one to the next,
        // and a mode shared by a third of the episodes: the data, not outliers.
        let shared = |e: usize, t: usize, x: f64| {
            if (40..55).contains(&t) {
                x + 3.0 + 0.2 * (e % 7) as f64
            } else {
                x
            }
        };
        assert!(judge(&episodes(shared)).is_empty());
        assert!(judge(&episodes(|e, _, x| if e % 3 == 0 { x + 9.0 } else { x })).is_empty());
        // Too few episodes to judge.
        assert!(judge(&episodes(offset(&[1]))[..4]).is_empty());
    }
}
