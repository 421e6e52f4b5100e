//! Repair after the audit (`act-data audit --fix OUT`): a new dataset, the source untouched.
//!
//! - Clean episodes are copied.
//! - Episodes with 1-2 dropped frames (flags `gap`, and `count` as its consequence) are filled in
//!   on the fps grid: numeric channels (actions, state) by natural cubic spline, camera channels
//!   by repeating the nearest frame. Frames that were there keep their exact values.
//! - Episodes with systematic drift are rejected, and so is anything else flagged.
//! - With `resample`, every episode is resampled to that frequency instead (spline for numbers,
//!   nearest frame for cameras), which also absorbs drift.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Serialize;

use crate::audit::{AuditConfig, AuditReport, Flag, audit_dataset};
use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};
use crate::info::{DEFAULT_FEATURES, Dtype, Feature};
use crate::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};

/// A natural cubic spline through `(x, y)`, `x` strictly increasing.
pub struct CubicSpline<'a> {
    x: &'a [f64],
    y: Vec<f64>,
    m: Vec<f64>,
}

impl<'a> CubicSpline<'a> {
    pub fn new(x: &'a [f64], y: Vec<f64>) -> Self {
        let n = x.len();
        let mut m = vec![0.0; n];
        if n > 2 {
            // Thomas algorithm on the tridiagonal system for the interior second derivatives.
            let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
            let k = n - 2;
            let mut diag = vec![0.0; k];
            let mut rhs = vec![0.0; k];
            for i in 0..k {
                diag[i] = 2.0 * (h[i] + h[i + 1]);
                rhs[i] = 6.0 * ((y[i + 2] - y[i + 1]) / h[i + 1] - (y[i + 1] - y[i]) / h[i]);
            }
            for i in 1..k {
                let w = h[i] / diag[i - 1];
                diag[i] -= w * h[i];
                rhs[i] -= w * rhs[i - 1];
            }
            for i in (0..k).rev() {
                let next = if i + 1 < k { m[i + 2] } else { 0.0 };
                m[i + 1] = (rhs[i] - h[i + 1] * next) / diag[i];
            }
        }
        Self { x, y, m }
    }

    pub fn eval(&self, t: f64) -> f64 {
        let n = self.x.len();
        if n == 1 {
            return self.y[0];
        }
        let i = self.x.partition_point(|&v| v <= t).clamp(1, n - 1) - 1;
        let (x0, x1) = (self.x[i], self.x[i + 1]);
        let h = x1 - x0;
        let (a, b) = (x1 - t, t - x0);
        self.m[i] * a.powi(3) / (6.0 * h)
            + self.m[i + 1] * b.powi(3) / (6.0 * h)
            + (self.y[i] / h - self.m[i] * h / 6.0) * a
            + (self.y[i + 1] / h - self.m[i + 1] * h / 6.0) * b
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "outcome", rename_all = "lowercase")]
pub enum Outcome {
    Kept,
    /// `inserted`: frame indices (in the repaired episode) that were filled in.
    Repaired {
        inserted: Vec<usize>,
    },
    Resampled {
        from_frames: usize,
        to_frames: usize,
    },
    Rejected {
        reason: String,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct RepairEntry {
    pub episode_index: usize,
    /// Its index in the new dataset; None when rejected.
    pub new_episode_index: Option<usize>,
    #[serde(flatten)]
    pub outcome: Outcome,
}

#[derive(Debug, Clone, Serialize)]
pub struct RepairReport {
    pub source: PathBuf,
    pub output: PathBuf,
    pub fps: f64,
    pub kept: usize,
    pub repaired: usize,
    pub resampled: usize,
    pub rejected: usize,
    pub episodes: Vec<RepairEntry>,
}

/// What to do with an episode, from its audit.
fn decide(a: &crate::audit::EpisodeAudit, cfg: &AuditConfig) -> std::result::Result<bool, String> {
    if a.flags.is_empty() {
        return Ok(false);
    }
    if a.flags.contains(&Flag::Drift) {
        return Err(format!(
            "systematic drift: {:.3} Hz against {} Hz",
            a.effective_fps, cfg.expected_fps
        ));
    }
    let only_drops = a.flags.iter().all(|f| matches!(f, Flag::Gap | Flag::Count));
    let count_ok = cfg.expected_frames.is_none_or(|e| {
        ((a.frames + a.dropped_frames) as f64 - e as f64).abs()
            <= crate::audit::COUNT_TOLERANCE * e as f64
    });
    if only_drops && (1..=2).contains(&a.dropped_frames) && count_ok {
        return Ok(true);
    }
    let flags: Vec<String> = a
        .flags
        .iter()
        .map(|f| format!("{f:?}").to_lowercase())
        .collect();
    Err(format!(
        "not repairable: flags [{}], {} dropped frames",
        flags.join(", "),
        a.dropped_frames
    ))
}

/// The source's own features, for a writer.
pub(crate) fn writer_features(ds: &LeRobotDataset) -> IndexMap<String, Feature> {
    ds.info
        .features
        .iter()
        .filter(|(k, f)| !DEFAULT_FEATURES.contains(&k.as_str()) && f.dtype != Dtype::String)
        .map(|(k, f)| (k.clone(), f.clone()))
        .collect()
}

/// How the source stores its cameras: PNG in the parquet (LeRobot's `image` dtype) or video.
pub(crate) fn image_storage(ds: &LeRobotDataset) -> ImageStorage {
    if ds.info.features.values().any(|f| f.dtype == Dtype::Image) {
        ImageStorage::Png
    } else {
        ImageStorage::Video
    }
}

/// Episode `e` as recorded, timestamps included.
pub(crate) fn copy_episode(ds: &LeRobotDataset, e: usize) -> Result<EpisodeData> {
    let ep = &ds.episodes[e];
    let t0 = ds.timestamp[ep.dataset_from_index] as f64;
    let grid: Vec<f64> = (ep.dataset_from_index..ep.dataset_to_index)
        .map(|i| ds.timestamp[i] as f64 - t0)
        .collect();
    let (mut data, _) = resample_episode(ds, e, &grid, true)?;
    data.timestamps = Some(grid.iter().map(|&t| t as f32).collect());
    Ok(data)
}

/// Rebuilds one episode on the time grid `grid` (seconds from the episode start).
fn resample_episode(
    ds: &LeRobotDataset,
    e: usize,
    grid: &[f64],
    keep_exact: bool,
) -> Result<(EpisodeData, Vec<usize>)> {
    let ep = &ds.episodes[e];
    let (from, n) = (ep.dataset_from_index, ep.length);
    let t0 = ds.timestamp[from] as f64;
    let ts: Vec<f64> = (from..from + n)
        .map(|i| ds.timestamp[i] as f64 - t0)
        .collect();
    // For every grid point: the source frame at that time, if there is one.
    let tol = 1e-3 / ds.fps();
    let exact: Vec<Option<usize>> = grid
        .iter()
        .map(|&t| {
            let j = ts.partition_point(|&v| v < t - tol);
            (keep_exact && j < n && (ts[j] - t).abs() <= tol).then_some(j)
        })
        .collect();
    let inserted: Vec<usize> = exact
        .iter()
        .enumerate()
        .filter(|(_, x)| x.is_none())
        .map(|(k, _)| k)
        .collect();
    let mut numeric = BTreeMap::new();
    for (key, col) in &ds.numeric {
        let mut out = vec![0f32; grid.len() * col.dim];
        for d in 0..col.dim {
            let y: Vec<f64> = (from..from + n).map(|i| col.row(i)[d] as f64).collect();
            let spline = CubicSpline::new(&ts, y);
            for (k, &t) in grid.iter().enumerate() {
                out[k * col.dim + d] = match exact[k] {
                    Some(j) => col.row(from + j)[d],
                    None => spline.eval(t) as f32,
                };
            }
        }
        numeric.insert(key.clone(), out);
    }
    let mut images = BTreeMap::new();
    for key in ds.camera_keys() {
        let frames = ds.frames(&key, from, n, None)?;
        let size = frames.len() / n;
        let mut out = Vec::with_capacity(grid.len() * size);
        for &t in grid {
            // Nearest source frame in time.
            let j = ts.partition_point(|&v| v < t).min(n - 1);
            let j = if j > 0 && (t - ts[j - 1]).abs() <= (ts[j] - t).abs() {
                j - 1
            } else {
                j
            };
            out.extend_from_slice(&frames[j * size..(j + 1) * size]);
        }
        images.insert(key, out);
    }
    let tasks = grid
        .iter()
        .map(|&t| {
            let j = ts.partition_point(|&v| v < t).min(n - 1);
            crate::sample::task_of(ds, from + j)
                .unwrap_or("")
                .to_string()
        })
        .collect();
    Ok((
        EpisodeData {
            tasks,
            numeric,
            images,
            timestamps: None,
        },
        inserted,
    ))
}

/// Writes the repaired (or resampled) copy of `ds` to `out` and reports every episode's fate.
pub fn repair(
    ds: &LeRobotDataset,
    out: &Path,
    cfg: &AuditConfig,
    resample_hz: Option<f64>,
) -> Result<(RepairReport, AuditReport)> {
    let audit = audit_dataset(ds, cfg);
    let fps = resample_hz.unwrap_or(cfg.expected_fps);
    if !(fps.is_finite() && fps > 0.0) {
        return Err(DataError::Invalid(format!(
            "resample frequency {fps} must be positive"
        )));
    }
    let mut wc = WriterConfig::new(fps, writer_features(ds));
    wc.robot_type = ds.info.robot_type.clone();
    wc.image_storage = image_storage(ds);
    let mut writer = DatasetWriter::create(out, wc)?;
    let mut entries = Vec::new();
    let mut next = 0;
    let bar = crate::progress::bar(audit.episodes.len() as u64, "episodes", "repairing");
    for (e, a) in audit.episodes.iter().enumerate() {
        bar.inc(1);
        let ep = &ds.episodes[e];
        let outcome = if let Some(hz) = resample_hz {
            let t0 = ds.timestamp[ep.dataset_from_index] as f64;
            let dur = ds.timestamp[ep.dataset_to_index - 1] as f64 - t0;
            let m = (dur * hz + 1e-6).floor() as usize + 1;
            if ep.length < 2 {
                Outcome::Rejected {
                    reason: "fewer than 2 frames".into(),
                }
            } else {
                let grid: Vec<f64> = (0..m).map(|k| k as f64 / hz).collect();
                let (data, _) = resample_episode(ds, e, &grid, false)?;
                writer.add_episode(data)?;
                Outcome::Resampled {
                    from_frames: ep.length,
                    to_frames: m,
                }
            }
        } else {
            match decide(a, cfg) {
                Err(reason) => Outcome::Rejected { reason },
                Ok(fill) => {
                    if fill {
                        let m = ep.length + a.dropped_frames;
                        let grid: Vec<f64> = (0..m).map(|k| k as f64 / fps).collect();
                        let (data, inserted) = resample_episode(ds, e, &grid, true)?;
                        writer.add_episode(data)?;
                        Outcome::Repaired { inserted }
                    } else {
                        writer.add_episode(copy_episode(ds, e)?)?;
                        Outcome::Kept
                    }
                }
            }
        };
        let new = (!matches!(outcome, Outcome::Rejected { .. })).then(|| {
            next += 1;
            next - 1
        });
        entries.push(RepairEntry {
            episode_index: ep.episode_index,
            new_episode_index: new,
            outcome,
        });
    }
    bar.finish_and_clear();
    if next == 0 {
        return Err(DataError::Invalid(format!(
            "every episode of {} was rejected; nothing to write",
            ds.root.display()
        )));
    }
    let output = writer.finish()?;
    let count = |f: fn(&Outcome) -> bool| entries.iter().filter(|e| f(&e.outcome)).count();
    let report = RepairReport {
        source: ds.root.clone(),
        output,
        fps,
        kept: count(|o| matches!(o, Outcome::Kept)),
        repaired: count(|o| matches!(o, Outcome::Repaired { .. })),
        resampled: count(|o| matches!(o, Outcome::Resampled { .. })),
        rejected: count(|o| matches!(o, Outcome::Rejected { .. })),
        episodes: entries,
    };
    Ok((report, audit))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spline_interpolates_a_smooth_signal() {
        let x: Vec<f64> = (0..50)
            .filter(|&i| i != 20)
            .map(|i| i as f64 * 0.1)
            .collect();
        let y: Vec<f64> = x.iter().map(|t| (1.3 * t).sin()).collect();
        let s = CubicSpline::new(&x, y.clone());
        assert!((s.eval(2.0) - (2.6f64).sin()).abs() < 1e-4);
        for (xi, yi) in x.iter().zip(&y) {
            assert!((s.eval(*xi) - yi).abs() < 1e-12, "passes through its knots");
        }
    }
}
