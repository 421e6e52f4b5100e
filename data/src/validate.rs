//! The playbook's normalization check: with the dataset's stored statistics, normalized actions
//! should have mean within 0.01 of 0 and std within 0.05 of 1 in every dimension, and 99.7% of
//! them should fall within [-3, 3]. A stale or wrong stats.json fails it.

use serde::Serialize;

use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};

pub const MEAN_TOL: f64 = 0.01;
pub const STD_TOL: f64 = 0.05;
pub const WITHIN_3: f64 = 0.997;
/// LeRobot's MEAN_STD normalization: (x - mean) / (std + eps).
pub const EPS: f64 = 1e-8;

#[derive(Debug, Clone, Serialize)]
pub struct DimVerdict {
    pub dim: usize,
    pub name: Option<String>,
    pub mean: f64,
    pub std: f64,
    pub within_3: f64,
    pub pass: bool,
    pub reasons: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub feature: String,
    pub frames: usize,
    pub dims: Vec<DimVerdict>,
    pub pass: bool,
}

/// Checks feature `key` (normally `action`) against the stored stats.
pub fn check(ds: &LeRobotDataset, key: &str) -> Result<Report> {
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
        let z: Vec<f64> = (0..n)
            .map(|i| (col.values[i * col.dim + d] as f64 - s.mean[d]) / (s.std[d] + EPS))
            .collect();
        let mean = z.iter().sum::<f64>() / n.max(1) as f64;
        let std = (z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
        let within_3 = z.iter().filter(|x| x.abs() <= 3.0).count() as f64 / n.max(1) as f64;
        let mut reasons = Vec::new();
        if s.std[d] < 1e-6 {
            reasons.push(format!("constant dimension (stored std {:.2e})", s.std[d]));
        }
        if mean.abs() > MEAN_TOL {
            reasons.push(format!("mean {mean:+.4} is more than {MEAN_TOL} from 0"));
        }
        if (std - 1.0).abs() > STD_TOL {
            reasons.push(format!("std {std:.4} is more than {STD_TOL} from 1"));
        }
        if within_3 < WITHIN_3 {
            reasons.push(format!(
                "{:.2}% within [-3, 3], want {:.1}%",
                within_3 * 100.0,
                WITHIN_3 * 100.0
            ));
        }
        dims.push(DimVerdict {
            dim: d,
            name: names.get(d).cloned(),
            mean,
            std,
            within_3,
            pass: reasons.is_empty(),
            reasons,
        });
    }
    let pass = dims.iter().all(|d| d.pass);
    Ok(Report {
        feature: key.to_string(),
        frames: n,
        dims,
        pass,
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
