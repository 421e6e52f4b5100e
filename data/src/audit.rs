//! The playbook's temporal audit, run on every trajectory before chunking.
//!
//! Per episode, from the timestamp column: the inter-frame intervals (mean, std, min, max), the
//! frame count against the duration times the fps, and the effective frequency. Flags:
//! - `jitter`: interval std above 10% of the mean interval. The std that decides it leaves out the
//!   gap intervals, so that one dropped frame is a gap and not also jitter; `std_interval_s`
//!   reports the std over all intervals, `jitter_std_s` the one without gaps;
//! - `gap`: an interval that skips one or more frames. The playbook says "a gap above 2x the
//!   expected interval"; one dropped frame makes a gap of exactly 2x, so an interval counts as a
//!   gap when it rounds to 2 or more frame periods (>= 1.5x), and the frames it skips are counted;
//! - `count`: the frame count more than 5% off the expected count: `duration * fps + 1`, or the
//!   expected episode length when one is given (a truncated recording has consistent timestamps);
//! - `drift`: the effective frequency more than 5% off the expected fps.

use serde::Serialize;

use crate::dataset::LeRobotDataset;

pub const JITTER_STD_FRACTION: f64 = 0.10;
pub const GAP_PERIODS: f64 = 1.5;
pub const COUNT_TOLERANCE: f64 = 0.05;
pub const DRIFT_TOLERANCE: f64 = 0.05;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Flag {
    Jitter,
    Gap,
    Count,
    Drift,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuditConfig {
    /// The control frequency the episodes should have (default: the dataset's fps).
    pub expected_fps: f64,
    /// The episode length every episode should have, when known.
    pub expected_frames: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeAudit {
    pub episode_index: usize,
    pub frames: usize,
    pub duration_s: f64,
    pub expected_frames: f64,
    pub mean_interval_s: f64,
    pub std_interval_s: f64,
    /// Std of the intervals that are not gaps: the timing noise.
    pub jitter_std_s: f64,
    pub min_interval_s: f64,
    pub max_gap_s: f64,
    pub effective_fps: f64,
    /// Frames missing inside the episode, from the gaps.
    pub dropped_frames: usize,
    /// Positions `i` (frame index within the episode) where the interval i-1 -> i is a gap.
    pub gap_after: Vec<usize>,
    pub flags: Vec<Flag>,
}

/// Observation against action timestamps in one episode, where a source records both.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alignment {
    pub episode_index: usize,
    pub mean_offset_s: f64,
    pub max_offset_s: f64,
    /// The offset reaches half a control period: actions pair with the wrong observations.
    pub misaligned: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditReport {
    pub expected_fps: f64,
    pub episodes: Vec<EpisodeAudit>,
    pub flagged_fraction: f64,
    pub mean_interval_s: f64,
    /// The same checks on extra per-stream timestamp columns (`observation.timestamp`,
    /// `action.timestamp`, ...), where the dataset has them.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub streams: std::collections::BTreeMap<String, Vec<EpisodeAudit>>,
    /// Observation against action timestamps, where both exist.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub alignment: Vec<Alignment>,
    /// Frames a source stream had no sample for, where an importer resampled several streams
    /// onto the dataset's clock (the timestamps are uniform; these frames were filled in).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub source_gaps: Vec<SourceGap>,
}

/// Frames of an episode where one source stream (a ROS topic) had no message near the tick.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SourceGap {
    pub episode_index: usize,
    pub stream: String,
    pub frames: Vec<usize>,
}

impl std::fmt::Display for SourceGap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "episode {}: dropped frames of `{}`: {} frames ({}), filled in when the streams were resampled",
            self.episode_index,
            self.stream,
            self.frames.len(),
            crate::clock::runs_text(&self.frames)
        )
    }
}

/// Audits one episode's timestamps (seconds).
pub fn audit_episode(episode_index: usize, ts: &[f64], cfg: &AuditConfig) -> EpisodeAudit {
    let n = ts.len();
    let period = 1.0 / cfg.expected_fps;
    let intervals: Vec<f64> = ts.windows(2).map(|w| w[1] - w[0]).collect();
    let m = intervals.len().max(1) as f64;
    let mean = intervals.iter().sum::<f64>() / m;
    let std = (intervals.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / m).sqrt();
    let min = intervals.iter().copied().fold(f64::INFINITY, f64::min);
    let max = intervals.iter().copied().fold(0.0, f64::max);
    let duration = if n > 1 { ts[n - 1] - ts[0] } else { 0.0 };
    let mut gap_after = Vec::new();
    let mut dropped = 0;
    for (i, d) in intervals.iter().enumerate() {
        if *d >= GAP_PERIODS * period {
            gap_after.push(i + 1);
            dropped += ((d / period).round() as usize).saturating_sub(1);
        }
    }
    let expected_frames = match cfg.expected_frames {
        Some(f) => f as f64,
        None => duration * cfg.expected_fps + 1.0,
    };
    // Effective frequency over the frames actually there: a dropped frame leaves it on target,
    // a clock running slow moves it.
    let effective_fps = if duration > 0.0 {
        (n - 1 + dropped) as f64 / duration
    } else {
        0.0
    };
    let regular: Vec<f64> = intervals
        .iter()
        .copied()
        .filter(|d| *d < GAP_PERIODS * period)
        .collect();
    let rm = regular.iter().sum::<f64>() / regular.len().max(1) as f64;
    let jitter_std = (regular.iter().map(|d| (d - rm).powi(2)).sum::<f64>()
        / regular.len().max(1) as f64)
        .sqrt();
    let mut flags = Vec::new();
    if regular.len() > 1 && jitter_std > JITTER_STD_FRACTION * rm {
        flags.push(Flag::Jitter);
    }
    if !gap_after.is_empty() {
        flags.push(Flag::Gap);
    }
    if (n as f64 - expected_frames).abs() > COUNT_TOLERANCE * expected_frames {
        flags.push(Flag::Count);
    }
    if n > 1 && (effective_fps - cfg.expected_fps).abs() > DRIFT_TOLERANCE * cfg.expected_fps {
        flags.push(Flag::Drift);
    }
    EpisodeAudit {
        episode_index,
        frames: n,
        duration_s: duration,
        expected_frames,
        mean_interval_s: mean,
        std_interval_s: std,
        jitter_std_s: jitter_std,
        min_interval_s: if min.is_finite() { min } else { 0.0 },
        max_gap_s: max,
        effective_fps,
        dropped_frames: dropped,
        gap_after,
        flags,
    }
}

/// Audits episodes given as timestamp arrays.
pub fn audit_timestamps(episodes: &[Vec<f64>], cfg: &AuditConfig) -> AuditReport {
    let audits: Vec<EpisodeAudit> = episodes
        .iter()
        .enumerate()
        .map(|(e, ts)| audit_episode(e, ts, cfg))
        .collect();
    let flagged = audits.iter().filter(|a| !a.flags.is_empty()).count();
    let total_intervals: usize = audits.iter().map(|a| a.frames.saturating_sub(1)).sum();
    let total_time: f64 = audits.iter().map(|a| a.duration_s).sum();
    AuditReport {
        expected_fps: cfg.expected_fps,
        flagged_fraction: flagged as f64 / audits.len().max(1) as f64,
        mean_interval_s: total_time / total_intervals.max(1) as f64,
        episodes: audits,
        streams: Default::default(),
        alignment: Vec::new(),
        source_gaps: Vec::new(),
    }
}

/// Per-episode values of a one-dimensional numeric column.
fn episode_column(ds: &LeRobotDataset, key: &str) -> Vec<Vec<f64>> {
    let col = &ds.numeric[key];
    ds.episodes
        .iter()
        .map(|ep| {
            (ep.dataset_from_index..ep.dataset_to_index)
                .map(|i| col.row(i)[0] as f64)
                .collect()
        })
        .collect()
}

/// Each episode's timestamps, in seconds.
pub fn episode_timestamps(ds: &LeRobotDataset) -> Vec<Vec<f64>> {
    ds.episodes
        .iter()
        .map(|ep| {
            ds.timestamp[ep.dataset_from_index..ep.dataset_to_index]
                .iter()
                .map(|&t| t as f64)
                .collect()
        })
        .collect()
}

pub fn audit_dataset(ds: &LeRobotDataset, cfg: &AuditConfig) -> AuditReport {
    let mut r = audit_timestamps(&episode_timestamps(ds), cfg);
    let stream_keys: Vec<&String> = ds
        .numeric
        .iter()
        .filter(|(k, c)| k.ends_with("timestamp") && c.dim == 1)
        .map(|(k, _)| k)
        .collect();
    for key in &stream_keys {
        let s = audit_timestamps(&episode_column(ds, key), cfg);
        r.streams.insert((*key).clone(), s.episodes);
    }
    let obs = stream_keys.iter().find(|k| k.starts_with("observation"));
    let act = stream_keys.iter().find(|k| k.starts_with("action"));
    if let (Some(o), Some(a)) = (obs, act) {
        let (o, a) = (episode_column(ds, o), episode_column(ds, a));
        for (e, (o, a)) in o.iter().zip(&a).enumerate() {
            let offsets: Vec<f64> = o.iter().zip(a).map(|(x, y)| (x - y).abs()).collect();
            let max = offsets.iter().copied().fold(0.0, f64::max);
            r.alignment.push(Alignment {
                episode_index: e,
                mean_offset_s: offsets.iter().sum::<f64>() / offsets.len().max(1) as f64,
                max_offset_s: max,
                misaligned: max >= 0.5 / cfg.expected_fps,
            });
        }
    }
    for (a, ep) in r.episodes.iter_mut().zip(&ds.episodes) {
        a.episode_index = ep.episode_index;
    }
    r
}

impl AuditReport {
    /// The report as the `--json` object of `act-data audit`.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }

    /// A human table, one row per episode, then the totals.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:>7} {:>7} {:>10} {:>10} {:>10} {:>9} {:>8}  flags",
            "episode", "frames", "mean dt", "std dt", "max gap", "eff. Hz", "dropped"
        );
        for a in &self.episodes {
            let flags: Vec<String> = a
                .flags
                .iter()
                .map(|f| format!("{f:?}").to_lowercase())
                .collect();
            let _ = writeln!(
                s,
                "{:>7} {:>7} {:>9.2}ms {:>9.2}ms {:>9.2}ms {:>9.3} {:>8}  {}",
                a.episode_index,
                a.frames,
                a.mean_interval_s * 1e3,
                a.std_interval_s * 1e3,
                a.max_gap_s * 1e3,
                a.effective_fps,
                a.dropped_frames,
                if flags.is_empty() {
                    "ok".into()
                } else {
                    flags.join(",")
                }
            );
        }
        let flagged = self.episodes.iter().filter(|a| !a.flags.is_empty()).count();
        let _ = writeln!(
            s,
            "{flagged} of {} episodes flagged ({:.1}%); mean interval {:.3} ms (expected {:.3} ms at {} Hz)",
            self.episodes.len(),
            self.flagged_fraction * 100.0,
            self.mean_interval_s * 1e3,
            1e3 / self.expected_fps,
            self.expected_fps
        );
        for (key, eps) in &self.streams {
            let flagged: Vec<usize> = eps
                .iter()
                .filter(|a| !a.flags.is_empty())
                .map(|a| a.episode_index)
                .collect();
            let _ = writeln!(
                s,
                "stream `{key}`: {} of {} episodes flagged {flagged:?}",
                flagged.len(),
                eps.len()
            );
        }
        if !self.alignment.is_empty() {
            let bad: Vec<usize> = self
                .alignment
                .iter()
                .filter(|a| a.misaligned)
                .map(|a| a.episode_index)
                .collect();
            let worst = self
                .alignment
                .iter()
                .map(|a| a.max_offset_s)
                .fold(0.0, f64::max);
            let _ = writeln!(
                s,
                "observation/action alignment: worst offset {:.2} ms; misaligned episodes {bad:?}",
                worst * 1e3
            );
        }
        for g in &self.source_gaps {
            let _ = writeln!(s, "{g}");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> AuditConfig {
        AuditConfig {
            expected_fps: 10.0,
            expected_frames: None,
        }
    }

    fn uniform(n: usize) -> Vec<f64> {
        (0..n).map(|i| i as f64 / 10.0).collect()
    }

    #[test]
    fn clean_episode_has_no_flags() {
        let a = audit_episode(0, &uniform(100), &cfg());
        assert!(a.flags.is_empty(), "{a:?}");
        assert!((a.effective_fps - 10.0).abs() < 1e-9);
    }

    #[test]
    fn one_dropped_frame_is_a_gap_only() {
        let mut ts = uniform(100);
        ts.remove(40);
        let a = audit_episode(0, &ts, &cfg());
        assert_eq!(a.flags, vec![Flag::Gap]);
        assert_eq!((a.dropped_frames, a.gap_after.clone()), (1, vec![40]));
    }
}
