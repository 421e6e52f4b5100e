//! Training metrics: one JSON object a line in `metrics.jsonl`, and the loss curves as `loss.png`.

use std::io::Write;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// One logged interval (averages over the steps since the previous line), or a validation pass.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Record {
    pub step: u64,
    /// "train" or "val".
    pub split: String,
    pub loss: f64,
    pub l1: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kld: Option<f64>,
    /// Global gradient norm before clipping (train only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr_backbone: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub samples_per_s: Option<f64>,
    /// Share of the step time spent waiting for the next batch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub data_wait: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub epoch: Option<u64>,
}

pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens `path` for appending. On resume from `step`, lines past `step` (written after that
    /// checkpoint by the interrupted run) are dropped first.
    pub fn open(path: &Path, resume_from: Option<u64>) -> Result<Self, TrainError> {
        match resume_from {
            Some(step) => {
                let kept: Vec<String> = read(path)
                    .unwrap_or_default()
                    .into_iter()
                    .filter(|r| r.step <= step)
                    .filter_map(|r| serde_json::to_string(&r).ok())
                    .collect();
                let mut text = kept.join("\n");
                if !text.is_empty() {
                    text.push('\n');
                }
                // Through a temporary file: on a full disk the old lines stay.
                act_data::error::write_atomic(path, text.as_bytes())?;
            }
            None => act_data::error::write_atomic(path, b"")?,
        }
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| TrainError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn write(&mut self, r: &Record) -> Result<(), TrainError> {
        let line = serde_json::to_string(r).map_err(|e| TrainError::Invalid(e.to_string()))?;
        writeln!(self.file, "{line}").map_err(|e| TrainError::io(&self.path, e))
    }
}

pub fn read(path: &Path) -> Result<Vec<Record>, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    // A last line without its newline is a write the run did not finish (a full disk, a
    // kill): the records before it are the log.
    let text = match text.rfind('\n') {
        Some(i) if !text.ends_with('\n') => &text[..=i],
        None if !text.is_empty() => "",
        _ => &text[..],
    };
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                TrainError::Invalid(format!("{}: line {}: {e}", path.display(), i + 1))
            })
        })
        .collect()
}

/// The training and validation loss (and L1) against the step, log-scaled, as a PNG.
pub fn plot_loss(records: &[Record], out: &Path, title: &str) -> Result<(), TrainError> {
    act_data::plot::draw_png(out, |png| draw_loss(records, out, png, title))
}

/// [`plot_loss`] onto `png` (`out` names the plot in errors).
fn draw_loss(
    records: &[Record],
    out: &Path,
    png: &mut act_data::plot::Png,
    title: &str,
) -> Result<(), TrainError> {
    let err =
        |e: &dyn std::fmt::Display| TrainError::Invalid(format!("{}: plot: {e}", out.display()));
    let series = |split: &str, f: fn(&Record) -> f64| -> Vec<(f64, f64)> {
        records
            .iter()
            .filter(|r| r.split == split)
            .map(|r| (r.step as f64, f(r)))
            .filter(|(_, v)| v.is_finite() && *v > 0.0)
            .collect()
    };
    let lines = [
        (
            "train loss",
            series("train", |r| r.loss),
            RGBColor(31, 119, 180),
        ),
        ("train L1", series("train", |r| r.l1), RGBColor(44, 160, 44)),
        ("val loss", series("val", |r| r.loss), RGBColor(214, 39, 40)),
        // The held-out L1 is what `act-train doctor`'s val_loss judges.
        ("val L1", series("val", |r| r.l1), RGBColor(255, 127, 14)),
    ];
    let all: Vec<&(f64, f64)> = lines.iter().flat_map(|l| l.1.iter()).collect();
    if all.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{}: no finite positive loss to plot",
            out.display()
        )));
    }
    let x_max = all.iter().map(|p| p.0).fold(1.0, f64::max);
    let y_min = all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let y_max = all.iter().map(|p| p.1).fold(0.0, f64::max);
    let root = png.area((900, 540));
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, (y_min * 0.9..y_max * 1.1).log_scale())
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("loss")
        .x_label_formatter(&|v| act_data::plot::tick_label(*v))
        .y_label_formatter(&|v| act_data::plot::tick_label(*v))
        // On the log scale plotters' default light lines crowd into a grey band at each decade.
        .y_max_light_lines(1)
        .draw()
        .map_err(|e| err(&e))?;
    for (name, pts, color) in lines {
        if pts.is_empty() {
            continue;
        }
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A last line cut short (the disk filled, or the run was killed, mid-write) is not the log:
    /// the records before it are read, and a resume keeps them; a bad line inside is an error.
    #[test]
    fn an_unfinished_last_line_is_dropped_and_a_bad_one_inside_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let line = |step: u64| format!(r#"{{"step":{step},"split":"train","loss":1.5,"l1":0.5}}"#);
        let cut = &line(3)[..20];
        std::fs::write(&p, format!("{}\n{}\n{cut}", line(1), line(2))).unwrap();
        let steps = |p: &Path| read(p).unwrap().iter().map(|r| r.step).collect::<Vec<_>>();
        assert_eq!(steps(&p), [1, 2]);
        drop(MetricsLog::open(&p, Some(2)).unwrap());
        assert_eq!(steps(&p), [1, 2]);
        assert!(std::fs::read_to_string(&p).unwrap().ends_with("}\n"));
        std::fs::write(&p, format!("{}\n{cut}\n{}\n", line(1), line(2))).unwrap();
        let err = read(&p).unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
        std::fs::write(&p, cut).unwrap();
        assert_eq!(steps(&p), Vec::<u64>::new());
    }
}
