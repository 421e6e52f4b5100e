//! The playbook's visual check of chunks: the action trajectories of an episode's first chunks,
//! one panel per action dimension, with the camera frame at each chunk start.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};
use crate::sample::FrameSource;
use crate::validate::dim_names;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// Registers the bundled DejaVu Sans as plotters' "sans-serif", so plots need no system fonts
/// ([`draw_png`] does it before drawing).
fn register_font() {
    REGISTER.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// An image in memory for plotters to draw on, written out as a PNG by [`draw_png`].
#[derive(Default)]
pub struct Png {
    rgb: Vec<u8>,
    size: (u32, u32),
}

impl Png {
    /// A `(width, height)` drawing area over this image's pixels (what any earlier area drew is
    /// discarded).
    pub fn area(&mut self, size: (u32, u32)) -> DrawingArea<BitMapBackend<'_>, Shift> {
        self.size = size;
        self.rgb = vec![255; size.0 as usize * size.1 as usize * 3];
        BitMapBackend::with_buffer(&mut self.rgb, size).into_drawing_area()
    }
}

/// Draws the PNG `out` through `draw`, in memory, then writes it beside `out` and renames it
/// into place: on a full disk the old file stays, or none, never a half-written one. The PNG is
/// encoded by the `image` crate the rest of act-rs uses (not plotters' own encoder, which would
/// build a second, older `image`).
pub fn draw_png<E: From<DataError>>(
    out: &Path,
    draw: impl FnOnce(&mut Png) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    use image::ImageEncoder;
    register_font();
    let mut png = Png::default();
    draw(&mut png)?;
    let (width, height) = png.size;
    if png.rgb.is_empty() {
        return Err(plot_err(out, "nothing was drawn").into());
    }
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(&png.rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| plot_err(out, e))?;
    crate::error::write_atomic(out, &bytes)?;
    Ok(())
}

fn plot_err(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Image {
        path: path.to_path_buf(),
        message: format!("plot: {e}"),
    }
}

/// The plots' series colours (matplotlib's first six), shared by every PNG act-rs writes.
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Plots the first `chunks` action chunks of `episode` and writes a PNG to `out`. Chunk k starts
/// at frame k*chunk_size, as the action queue executes them; the part of a chunk past the episode
/// end is drawn thin, as the repeated last action that training sees there (`action_is_pad`).
pub fn plot_chunks(
    ds: &LeRobotDataset,
    frames: &dyn FrameSource,
    episode: usize,
    chunks: usize,
    chunk_size: usize,
    key: &str,
    out: &Path,
) -> Result<()> {
    draw_png(out, |png| {
        draw_chunks(ds, frames, [episode, chunks, chunk_size], key, out, png)
    })
}

/// [`plot_chunks`] onto `png` (`out` names the plot in errors).
fn draw_chunks(
    ds: &LeRobotDataset,
    frames: &dyn FrameSource,
    [episode, chunks, chunk_size]: [usize; 3],
    key: &str,
    out: &Path,
    png: &mut Png,
) -> Result<()> {
    let ep = ds.episodes.get(episode).ok_or_else(|| {
        DataError::Invalid(format!(
            "episode {episode} does not exist ({} episodes)",
            ds.episodes.len()
        ))
    })?;
    let col = ds.numeric_feature(key)?;
    let names = dim_names(&ds.info.features[key].names);
    let cams = ds.camera_keys();
    let dim = col.dim;
    let ncols = if dim > 8 { 2 } else { 1 };
    let nrows = dim.div_ceil(ncols);
    let panel_h = 150u32;
    let thumb_h = if cams.is_empty() { 0 } else { 160u32 };
    let width = 1400u32;
    let height = 60 + thumb_h * cams.len() as u32 + panel_h * nrows as u32;
    let root = png.area((width, height));
    root.fill(&WHITE).map_err(|e| plot_err(out, e))?;
    let (title, rest) = root.split_vertically(50);
    title
        .titled(
            &format!("episode {episode}: first {chunks} chunks of `{key}` (chunk_size {chunk_size}, {} frames)", ep.length),
            ("sans-serif", 22),
        )
        .map_err(|e| plot_err(out, e))?;
    let (thumbs, panels) = rest.split_vertically(thumb_h * cams.len() as u32);
    // Camera frames at each chunk start.
    for (ci, cam) in cams.iter().enumerate() {
        let row = thumbs.split_evenly((cams.len().max(1), 1))[ci].clone();
        let cells = row.split_evenly((1, chunks.max(1)));
        let (fh, fw) = frames.frame_size(cam)?;
        for (k, cell) in cells.iter().enumerate() {
            let t = k * chunk_size;
            if t >= ep.length {
                continue;
            }
            let rgb = frames.frame(cam, ep.dataset_from_index + t)?;
            let th = thumb_h - 24;
            let tw = ((fw as f64 / fh as f64) * th as f64) as u32;
            let img = image::RgbImage::from_raw(fw as u32, fh as u32, rgb.into_owned())
                .ok_or_else(|| plot_err(out, "frame size mismatch"))?;
            let small =
                image::imageops::resize(&img, tw, th, image::imageops::FilterType::Triangle);
            let bmp = BitMapElement::<(i32, i32)>::with_owned_buffer(
                (10, 20),
                (tw, th),
                small.into_raw(),
            )
            .ok_or_else(|| plot_err(out, "thumbnail buffer"))?;
            cell.draw(&bmp).map_err(|e| plot_err(out, e))?;
            cell.draw(&Text::new(
                format!("{cam} @ frame {t}"),
                (10, 2),
                ("sans-serif", 14),
            ))
            .map_err(|e| plot_err(out, e))?;
        }
    }
    let horizon = (chunks * chunk_size) as f64;
    for (d, area) in panels
        .split_evenly((nrows, ncols))
        .iter()
        .enumerate()
        .take(dim)
    {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for t in 0..(chunks * chunk_size) {
            let v = col.row(ep.dataset_from_index + t.min(ep.length - 1))[d] as f64;
            lo = lo.min(v);
            hi = hi.max(v);
        }
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let label = names
            .get(d)
            .filter(|n| !n.is_empty())
            .cloned()
            .unwrap_or_else(|| format!("{key}[{d}]"));
        let mut chart = ChartBuilder::on(area)
            .caption(label, ("sans-serif", 14))
            .margin(6)
            .x_label_area_size(20)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..horizon, (lo - pad)..(hi + pad))
            .map_err(|e| plot_err(out, e))?;
        chart
            .configure_mesh()
            .x_labels(6)
            .y_labels(4)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style(("sans-serif", 11))
            .draw()
            .map_err(|e| plot_err(out, e))?;
        for k in 0..chunks {
            let color = PALETTE[k % PALETTE.len()];
            let start = k * chunk_size;
            let pts = |range: std::ops::Range<usize>| -> Vec<(f64, f64)> {
                range
                    .map(|t| {
                        (
                            t as f64,
                            col.row(ep.dataset_from_index + t.min(ep.length - 1))[d] as f64,
                        )
                    })
                    .collect()
            };
            let end = (start + chunk_size).min(ep.length);
            if start < end {
                chart
                    .draw_series(LineSeries::new(pts(start..end), color.stroke_width(2)))
                    .map_err(|e| plot_err(out, e))?;
            }
            // Padded steps (past the episode end) repeat the last action; drawn thin.
            let pad_start = start.max(ep.length.saturating_sub(1));
            if start + chunk_size > ep.length && pad_start < start + chunk_size {
                chart
                    .draw_series(LineSeries::new(
                        pts(pad_start..start + chunk_size),
                        color.mix(0.35).stroke_width(1),
                    ))
                    .map_err(|e| plot_err(out, e))?;
            }
        }
    }
    root.present().map_err(|e| plot_err(out, e))?;
    Ok(())
}

/// An axis tick as a person writes it: at most 4 significant digits, no trailing zeros
/// (plotters' default prints the float's full expansion, e.g. `0.6000000000000001`).
pub fn tick_label(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 8) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tick_tests {
    #[test]
    fn ticks_read_as_written() {
        use super::tick_label;
        assert_eq!(tick_label(0.6000000000000001), "0.6");
        assert_eq!(tick_label(0.012345), "0.01235");
        assert_eq!(tick_label(1500.0), "1500");
        assert_eq!(tick_label(-2.5), "-2.5");
        assert_eq!(tick_label(0.0), "0");
    }
}
