//! Normalization statistics, as LeRobot computes and stores them in `meta/stats.json`.
//!
//! Numeric features: min, max, mean, std (population), count and the quantiles q01 q10 q50 q90 q99
//! per dimension, over every frame of the dataset (LeRobot aggregates per-episode moments with the
//! parallel algorithm, which gives the same global mean and std). Quantiles here are exact global
//! ones (linear interpolation, numpy's default); LeRobot approximates them with per-episode
//! histograms averaged over episodes, so its quantiles differ slightly.
//!
//! Cameras: per channel over [0, 1], from LeRobot's frame sample: per episode
//! `estimate_num_samples(len)` evenly spaced frames, each strided down to about 150 px, so the
//! numbers agree with the ones LeRobot stores.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{Map, Value};

use crate::error::{DataError, Result, read_json, write_atomic};

pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    /// Shape of each statistic: [D] for vectors, [3, 1, 1] for cameras.
    pub shape: Vec<usize>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// q01 .. q99, where present.
    pub quantiles: BTreeMap<String, Vec<f64>>,
}

/// Stats of every feature, by key.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DatasetStats(pub BTreeMap<String, FeatureStats>);

impl DatasetStats {
    pub fn load(path: &Path) -> Result<Self> {
        let v: Value = read_json(path)?;
        Self::from_json(&v, path)
    }

    pub fn from_json(v: &Value, path: &Path) -> Result<Self> {
        let obj = v
            .as_object()
            .ok_or_else(|| DataError::field(path, "(root)", "expected an object of features"))?;
        let mut out = BTreeMap::new();
        for (key, fv) in obj {
            out.insert(key.clone(), FeatureStats::from_json(fv, path, key)?);
        }
        Ok(Self(out))
    }

    pub fn to_json(&self) -> Value {
        Value::Object(
            self.0
                .iter()
                .map(|(k, s)| (k.clone(), s.to_json()))
                .collect(),
        )
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.to_json())
            .map_err(|e| DataError::Invalid(e.to_string()))?;
        write_atomic(path, text.as_bytes())
    }

    /// The stats of `key`, or an error naming the file, the feature and the statistic.
    pub fn require(&self, key: &str, what: &Path) -> Result<&FeatureStats> {
        self.0.get(key).ok_or_else(|| {
            DataError::field(
                what,
                key,
                format!(
                    "no statistics for this feature (stats hold {:?})",
                    self.0.keys().collect::<Vec<_>>()
                ),
            )
        })
    }
}

impl FeatureStats {
    fn from_json(v: &Value, path: &Path, key: &str) -> Result<Self> {
        let get = |name: &str| -> Result<(Vec<usize>, Vec<f64>)> {
            let x = v.get(name).ok_or_else(|| {
                DataError::field(path, format!("{key}.{name}"), "missing statistic")
            })?;
            let mut shape = Vec::new();
            let mut flat = Vec::new();
            flatten(x, 0, &mut shape, &mut flat)
                .map_err(|m| DataError::field(path, format!("{key}.{name}"), m))?;
            Ok((shape, flat))
        };
        let (shape, mean) = get("mean")?;
        let check = |name: &str| -> Result<Vec<f64>> {
            let (s, f) = get(name)?;
            if f.len() != mean.len() {
                return Err(DataError::field(
                    path,
                    format!("{key}.{name}"),
                    format!("shape {s:?} disagrees with mean's {shape:?}"),
                ));
            }
            Ok(f)
        };
        let min = check("min")?;
        let max = check("max")?;
        let std = check("std")?;
        let mut quantiles = BTreeMap::new();
        for (_, q) in QUANTILES {
            if v.get(q).is_some() {
                quantiles.insert(q.to_string(), check(q)?);
            }
        }
        let count = match v.get("count") {
            Some(_) => get("count")?.1.first().copied().unwrap_or(0.0) as u64,
            None => 0,
        };
        Ok(Self {
            shape,
            min,
            max,
            mean,
            std,
            count,
            quantiles,
        })
    }

    fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("min".into(), nest(&self.min, &self.shape));
        m.insert("max".into(), nest(&self.max, &self.shape));
        m.insert("mean".into(), nest(&self.mean, &self.shape));
        m.insert("std".into(), nest(&self.std, &self.shape));
        m.insert("count".into(), Value::from(vec![self.count]));
        for (_, q) in QUANTILES {
            if let Some(v) = self.quantiles.get(q) {
                m.insert(q.into(), nest(v, &self.shape));
            }
        }
        Value::Object(m)
    }
}

fn flatten(
    v: &Value,
    depth: usize,
    shape: &mut Vec<usize>,
    out: &mut Vec<f64>,
) -> Result<(), String> {
    match v {
        Value::Array(a) => {
            if shape.len() == depth {
                shape.push(a.len());
            } else if shape[depth] != a.len() {
                return Err("ragged nested list".into());
            }
            for x in a {
                flatten(x, depth + 1, shape, out)?;
            }
            Ok(())
        }
        Value::Number(n) => {
            out.push(n.as_f64().unwrap_or(f64::NAN));
            Ok(())
        }
        other => Err(format!("expected a number or a list, found {other}")),
    }
}

fn nest(flat: &[f64], shape: &[usize]) -> Value {
    if shape.len() <= 1 {
        return Value::from(flat.to_vec());
    }
    let inner: usize = shape[1..].iter().product();
    Value::Array(
        flat.chunks(inner.max(1))
            .map(|c| nest(c, &shape[1..]))
            .collect(),
    )
}

/// Exact per-column statistics of `n` rows of `dim` values (row-major).
pub fn column_stats(values: &[f32], dim: usize, shape: Vec<usize>) -> FeatureStats {
    let n = values.len() / dim.max(1);
    let mut s = FeatureStats {
        shape,
        min: vec![f64::INFINITY; dim],
        max: vec![f64::NEG_INFINITY; dim],
        mean: vec![0.0; dim],
        std: vec![0.0; dim],
        count: n as u64,
        quantiles: BTreeMap::new(),
    };
    let mut col = Vec::with_capacity(n);
    let mut qs: Vec<Vec<f64>> = vec![vec![0.0; dim]; QUANTILES.len()];
    for d in 0..dim {
        col.clear();
        col.extend((0..n).map(|r| values[r * dim + d] as f64));
        let mean = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        s.mean[d] = mean;
        s.std[d] = var.sqrt();
        col.sort_by(f64::total_cmp);
        s.min[d] = col.first().copied().unwrap_or(f64::NAN);
        s.max[d] = col.last().copied().unwrap_or(f64::NAN);
        for (qi, (q, _)) in QUANTILES.iter().enumerate() {
            qs[qi][d] = quantile_sorted(&col, *q);
        }
    }
    for ((_, name), v) in QUANTILES.iter().zip(qs) {
        s.quantiles.insert(name.to_string(), v);
    }
    s
}

/// numpy's default ("linear") quantile of sorted data.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

/// LeRobot's `estimate_num_samples`.
pub fn estimate_num_samples(len: usize) -> usize {
    let min = 100.min(len);
    ((len as f64).powf(0.75) as usize).clamp(0, 10_000).max(min)
}

/// LeRobot's `sample_indices`: evenly spaced frame positions, rounded half to even as numpy does.
pub fn sample_indices(len: usize) -> Vec<usize> {
    let n = estimate_num_samples(len);
    if n == 0 {
        return Vec::new();
    }
    if n == 1 {
        return vec![0];
    }
    let last = (len - 1) as f64;
    (0..n)
        .map(|i| (last * i as f64 / (n - 1) as f64).round_ties_even() as usize)
        .collect()
}

/// LeRobot's `auto_downsample_height_width` stride.
pub fn downsample_stride(h: usize, w: usize) -> usize {
    if h.max(w) < 300 {
        1
    } else if w > h {
        w / 150
    } else {
        h / 150
    }
}

/// Camera statistics accumulated over LeRobot's frame sample: per-channel histograms of the
/// sampled, strided pixels. Pooling pixels over episodes equals LeRobot's count-weighted
/// aggregation of per-episode moments, since every frame has the same number of pixels.
#[derive(Debug, Clone)]
pub struct CameraStats {
    height: usize,
    width: usize,
    stride: usize,
    frames: u64,
    pixels: u64,
    hist: Box<[[u64; 256]; 3]>,
}

impl CameraStats {
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            stride: downsample_stride(height, width),
            frames: 0,
            pixels: 0,
            hist: Box::new([[0; 256]; 3]),
        }
    }

    /// Adds the sampled frames of one episode given as packed RGB24 `[n, H, W, 3]`.
    pub fn add_episode(&mut self, frames: &[u8], n: usize) {
        let size = self.height * self.width * 3;
        for i in sample_indices(n) {
            self.add_frame(&frames[i * size..(i + 1) * size]);
        }
    }

    /// Adds one sampled frame (packed RGB24 HxWx3).
    pub fn add_frame(&mut self, rgb: &[u8]) {
        self.frames += 1;
        let w = self.width;
        for y in (0..self.height).step_by(self.stride) {
            for x in (0..w).step_by(self.stride) {
                let p = (y * w + x) * 3;
                self.hist[0][rgb[p] as usize] += 1;
                self.hist[1][rgb[p + 1] as usize] += 1;
                self.hist[2][rgb[p + 2] as usize] += 1;
                self.pixels += 1;
            }
        }
    }

    pub fn finish(&self) -> FeatureStats {
        let n = self.pixels.max(1) as f64;
        let mut s = FeatureStats {
            shape: vec![3, 1, 1],
            min: vec![0.0; 3],
            max: vec![0.0; 3],
            mean: vec![0.0; 3],
            std: vec![0.0; 3],
            count: self.frames,
            quantiles: BTreeMap::new(),
        };
        for c in 0..3 {
            let h = &self.hist[c];
            let sum: f64 = (0..256).map(|v| v as f64 * h[v] as f64).sum();
            let mean = sum / n;
            let var: f64 = (0..256)
                .map(|v| (v as f64 - mean).powi(2) * h[v] as f64)
                .sum::<f64>()
                / n;
            s.mean[c] = mean / 255.0;
            s.std[c] = var.sqrt() / 255.0;
            s.min[c] = (0..256).find(|&v| h[v] > 0).unwrap_or(0) as f64 / 255.0;
            s.max[c] = (0..256).rev().find(|&v| h[v] > 0).unwrap_or(0) as f64 / 255.0;
        }
        for (q, name) in QUANTILES {
            let v = (0..3)
                .map(|c| hist_quantile(&self.hist[c], self.pixels, q) / 255.0)
                .collect();
            s.quantiles.insert(name.to_string(), v);
        }
        s
    }
}

/// numpy's linear quantile over the multiset a 256-bin histogram describes.
fn hist_quantile(hist: &[u64; 256], n: u64, q: f64) -> f64 {
    if n == 0 {
        return f64::NAN;
    }
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as u64;
    let frac = pos - lo as f64;
    let at = |k: u64| -> f64 {
        let mut acc = 0;
        for (v, &c) in hist.iter().enumerate() {
            acc += c;
            if acc > k {
                return v as f64;
            }
        }
        255.0
    };
    let a = at(lo);
    let b = at((lo + 1).min(n - 1));
    a + (b - a) * frac
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_indices_match_numpy() {
        // np.round(np.linspace(0, 9, 10)) and lerobot's counts for longer episodes.
        assert_eq!(sample_indices(10), (0..10).collect::<Vec<_>>());
        assert_eq!(estimate_num_samples(1000), 177);
        assert_eq!(estimate_num_samples(20000), 1681);
        assert_eq!(sample_indices(400).len(), 100);
    }

    #[test]
    fn exact_quantiles_interpolate_linearly() {
        let s = column_stats(&[1.0, 2.0, 3.0, 4.0, 5.0], 1, vec![1]);
        assert_eq!(s.quantiles["q50"], vec![3.0]);
        assert!((s.quantiles["q10"][0] - 1.4).abs() < 1e-12);
        assert!((s.std[0] - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn histogram_quantile_equals_sorted_quantile() {
        let data: Vec<u8> = (0..1000u32).map(|i| ((i * 37) % 251) as u8).collect();
        let mut hist = [0u64; 256];
        data.iter().for_each(|&v| hist[v as usize] += 1);
        let mut sorted: Vec<f64> = data.iter().map(|&v| v as f64).collect();
        sorted.sort_by(f64::total_cmp);
        for (q, _) in QUANTILES {
            assert_eq!(hist_quantile(&hist, 1000, q), quantile_sorted(&sorted, q));
        }
    }
}
