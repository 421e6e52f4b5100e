//! Success rate against training wall-clock minutes: the points a training run evaluated along
//! the way (scripts/vision-job.sh appends one per segment), drawn beside the published figures.

use std::path::Path;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::EvalError;
use crate::sim::Task;

/// One evaluation of one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Training steps the checkpoint had taken.
    pub step: u64,
    /// Training wall-clock minutes up to that checkpoint (recording and evaluation excluded).
    pub train_minutes: f64,
    pub success_rate: f64,
    /// Episodes evaluated (seeds `seed`..`seed + episodes`).
    pub episodes: usize,
    pub seed: u64,
    /// The series the point belongs to, e.g. "20 episodes, action queue".
    pub label: String,
    /// The rollout's `chunk_boundary_ratio`, when it had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_boundary_ratio: Option<f64>,
}

impl CurvePoint {
    /// The Wilson interval at 95% of the point's success rate over its episodes.
    pub fn ci95(&self) -> [f64; 2] {
        let k = (self.success_rate * self.episodes as f64).round() as usize;
        crate::interval::wilson_ci95(k, self.episodes)
    }
}

/// The published success rates for a task: (figure, label).
pub fn published(task: Task) -> &'static [(f64, &'static str)] {
    match task {
        Task::TransferCube => &[
            (0.86, "ACT paper: 86% (scripted data, 480x640)"),
            (0.876, "LeRobot: 87.6% (human data)"),
        ],
        Task::Insertion => &[(0.32, "ACT paper: 32% (scripted data, 480x640)")],
    }
}

/// Reads a JSON-lines file of [`CurvePoint`]s; an error names the file and the line.
pub fn read_points(path: &Path) -> Result<Vec<CurvePoint>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let mut points = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let p: CurvePoint = serde_json::from_str(line).map_err(|e| {
            EvalError::Invalid(format!(
                "{} line {}: {e} (expected {{\"step\", \"train_minutes\", \"success_rate\", \"episodes\", \"seed\", \"label\"}})",
                path.display(),
                i + 1
            ))
        })?;
        if !(0.0..=1.0).contains(&p.success_rate) || !p.train_minutes.is_finite() {
            return Err(EvalError::Invalid(format!(
                "{} line {}: success_rate {} must lie in [0, 1] and train_minutes {} be finite",
                path.display(),
                i + 1,
                p.success_rate,
                p.train_minutes
            )));
        }
        points.push(p);
    }
    if points.is_empty() {
        return Err(EvalError::Invalid(format!(
            "{}: no evaluation points",
            path.display()
        )));
    }
    Ok(points)
}

/// Success (%) against training minutes, one line per label, the task's published figures as
/// dashed grey lines.
pub fn plot_curve(
    points: &[CurvePoint],
    task: Task,
    title: &str,
    out: &Path,
) -> Result<(), EvalError> {
    act_data::plot::draw_png(out, |png| draw_curve(points, task, title, out, png))
}

/// [`plot_curve`] onto `png` (`out` names the plot in errors).
fn draw_curve(
    points: &[CurvePoint],
    task: Task,
    title: &str,
    out: &Path,
    png: &mut act_data::plot::Png,
) -> Result<(), EvalError> {
    let err = |e: &dyn std::fmt::Display| {
        EvalError::Invalid(format!("{}: curve plot: {e}", out.display()))
    };
    let x_max = points
        .iter()
        .map(|p| p.train_minutes)
        .fold(1.0_f64, f64::max)
        * 1.05;
    let root = png.area((900, 520));
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..x_max, 0.0..105.0)
        .map_err(|e| err(&e))?;
    c.configure_mesh()
        .x_desc("training wall-clock minutes")
        .y_desc("success (%)")
        .x_label_formatter(&|v| act_data::plot::tick_label(*v))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .x_max_light_lines(1)
        .y_max_light_lines(1)
        .draw()
        .map_err(|e| err(&e))?;
    // The published figures: dashed, a grey each (dark, then light), so two close ones part.
    for (k, &(rate, label)) in published(task).iter().enumerate() {
        let grey = if k == 0 {
            RGBColor(70, 70, 70)
        } else {
            RGBColor(160, 160, 160)
        };
        let y = rate * 100.0;
        c.draw_series(DashedLineSeries::new(
            [(0.0, y), (x_max, y)],
            8,
            5,
            grey.stroke_width(2),
        ))
        .map_err(|e| err(&e))?
        .label(label)
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], grey.stroke_width(2)));
    }
    let mut labels: Vec<&str> = Vec::new();
    for p in points {
        if !labels.contains(&p.label.as_str()) {
            labels.push(&p.label);
        }
    }
    for (k, label) in labels.iter().enumerate() {
        let color = act_data::plot::PALETTE[k % act_data::plot::PALETTE.len()];
        let mut series: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| p.label == *label)
            .map(|p| (p.train_minutes, p.success_rate * 100.0))
            .collect();
        series.sort_by(|a, b| a.0.total_cmp(&b.0));
        c.draw_series(LineSeries::new(series.clone(), color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(*label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2)));
        c.draw_series(
            series
                .iter()
                .map(|&(x, y)| Circle::new((x, y), 4, color.filled())),
        )
        .map_err(|e| err(&e))?;
        // Each point's 95% interval over its episodes.
        c.draw_series(points.iter().filter(|p| p.label == *label).map(|p| {
            let [lo, hi] = p.ci95();
            PathElement::new(
                vec![(p.train_minutes, lo * 100.0), (p.train_minutes, hi * 100.0)],
                color.mix(0.6).stroke_width(2),
            )
        }))
        .map_err(|e| err(&e))?;
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_are_read_and_bad_lines_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("curve.jsonl");
        std::fs::write(
            &p,
            "{\"step\":500,\"train_minutes\":9.5,\"success_rate\":0.25,\"episodes\":20,\"seed\":1000,\"label\":\"q\"}\n\n\
             {\"step\":1000,\"train_minutes\":19.0,\"success_rate\":0.6,\"episodes\":20,\"seed\":1000,\"label\":\"q\"}\n",
        )
        .unwrap();
        let pts = read_points(&p).unwrap();
        assert_eq!(pts.len(), 2);
        assert_eq!((pts[1].step, pts[1].success_rate), (1000, 0.6));

        std::fs::write(&p, "{\"step\":500,\"train_minutes\":9.5}\n").unwrap();
        let e = read_points(&p).unwrap_err().to_string();
        assert!(
            e.contains("curve.jsonl line 1") && e.contains("success_rate"),
            "{e}"
        );
        std::fs::write(
            &p,
            "{\"step\":5,\"train_minutes\":1,\"success_rate\":1.5,\"episodes\":2,\"seed\":0,\"label\":\"q\"}\n",
        )
        .unwrap();
        let e = read_points(&p).unwrap_err().to_string();
        assert!(e.contains("[0, 1]"), "{e}");
        std::fs::write(&p, "\n").unwrap();
        assert!(
            read_points(&p)
                .unwrap_err()
                .to_string()
                .contains("no evaluation points")
        );
    }

    #[test]
    fn curve_plot_is_written() {
        let pts: Vec<CurvePoint> = (1..=6)
            .map(|i| CurvePoint {
                step: 500 * i,
                train_minutes: 10.0 * i as f64,
                success_rate: 0.15 * i as f64,
                episodes: 20,
                seed: 1000,
                label: "20 episodes, action queue".into(),
                chunk_boundary_ratio: None,
            })
            .chain([CurvePoint {
                step: 3000,
                train_minutes: 60.0,
                success_rate: 0.9,
                episodes: 50,
                seed: 1000,
                label: "50 episodes, action queue".into(),
                chunk_boundary_ratio: Some(1.2),
            }])
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("curve.png");
        plot_curve(&pts, Task::TransferCube, "transfer cube", &out).unwrap();
        let png = std::fs::read(&out).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        assert_eq!((be(&png[16..20]), be(&png[20..24])), (900, 520));
    }
}
