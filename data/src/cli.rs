//! What the `act-data` commands print. Kept in the library so the binary only parses and
//! delegates, and so tests can check the output.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::json;

use crate::chunk::ChunkConfig;
use crate::dataset::LeRobotDataset;
use crate::error::Result;
use crate::sample::{DirectFrames, HostData, build_sample, task_of, write_safetensors};
use crate::stats::DatasetStats;
use crate::validate::Report;

pub fn open(path: &Path) -> Result<LeRobotDataset> {
    LeRobotDataset::open(path)
}

pub fn info_json(ds: &LeRobotDataset) -> Result<String> {
    let features: serde_json::Map<String, serde_json::Value> = ds
        .info
        .features
        .iter()
        .map(|(k, f)| (k.clone(), json!({"dtype": f.dtype, "shape": f.shape})))
        .collect();
    let lengths: Vec<usize> = ds.episodes.iter().map(|e| e.length).collect();
    let v = json!({
        "path": ds.root,
        "codebase_version": ds.info.codebase_version,
        "robot_type": ds.info.robot_type,
        "fps": ds.info.fps,
        "episodes": ds.episodes.len(),
        "frames": ds.num_frames(),
        "episode_lengths": lengths,
        "cameras": ds.camera_keys(),
        "tasks": ds.tasks,
        "features": features,
        "has_stats": ds.stats.is_some(),
    });
    Ok(
        serde_json::to_string_pretty(&v).map_err(|e| crate::DataError::Invalid(e.to_string()))?
            + "\n",
    )
}

pub fn info_text(ds: &LeRobotDataset) -> String {
    let mut s = String::new();
    let lengths: Vec<usize> = ds.episodes.iter().map(|e| e.length).collect();
    let (min, max) = (
        lengths.iter().min().copied().unwrap_or(0),
        lengths.iter().max().copied().unwrap_or(0),
    );
    let _ = writeln!(s, "dataset   {}", ds.root.display());
    let _ = writeln!(s, "version   {}", ds.info.codebase_version);
    if let Some(r) = &ds.info.robot_type {
        let _ = writeln!(s, "robot     {r}");
    }
    let _ = writeln!(s, "fps       {}", ds.info.fps);
    let _ = writeln!(
        s,
        "episodes  {} (length {min}..{max}, {:.1} s of data)",
        ds.episodes.len(),
        ds.num_frames() as f64 / ds.info.fps
    );
    let _ = writeln!(s, "frames    {}", ds.num_frames());
    let _ = writeln!(
        s,
        "stats     {}",
        if ds.stats.is_some() {
            "meta/stats.json"
        } else {
            "none (run `act-data stats --write`)"
        }
    );
    let _ = writeln!(
        s,
        "cameras   {}",
        if ds.camera_keys().is_empty() {
            "none".into()
        } else {
            ds.camera_keys().join(", ")
        }
    );
    let _ = writeln!(s, "tasks");
    for (i, t) in ds.tasks.iter().enumerate() {
        let _ = writeln!(s, "  {i:>3}  {t}");
    }
    let _ = writeln!(s, "features");
    for (k, f) in &ds.info.features {
        let _ = writeln!(
            s,
            "  {k:<40} {:<8} {:?}",
            format!("{:?}", f.dtype).to_lowercase(),
            f.shape
        );
    }
    s
}

/// Statistics of every feature; camera frames are decoded one episode at a time.
pub fn compute_stats(ds: &LeRobotDataset) -> Result<DatasetStats> {
    let frames = DirectFrames::new(ds, None);
    crate::dataset_stats::compute(ds, &frames)
}

pub fn stats_text(stats: &DatasetStats) -> String {
    let mut s = String::new();
    for (k, f) in &stats.0 {
        let _ = writeln!(s, "{k} (count {})", f.count);
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:9.4}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = writeln!(s, "  mean {}", fmt(&f.mean));
        let _ = writeln!(s, "  std  {}", fmt(&f.std));
        let _ = writeln!(s, "  min  {}", fmt(&f.min));
        let _ = writeln!(s, "  max  {}", fmt(&f.max));
    }
    s
}

pub fn validate_text(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "normalization check of `{}` over {} frames of {} episodes (stored stats{})",
        r.feature,
        r.frames,
        r.episodes,
        if r.strict { ", strict" } else { "" }
    );
    let _ = writeln!(
        s,
        "{:>4} {:<16} {:>9} {:>8} {:>9} {:>8}  verdict",
        "dim", "name", "mean", "std", "in ±3σ", "episode"
    );
    for d in &r.dims {
        let verdict = if !d.pass {
            format!("FAIL: {}", d.reasons.join("; "))
        } else if d.warnings.is_empty() {
            "ok".to_string()
        } else {
            format!("ok, {}", d.warnings.join("; "))
        };
        let _ = writeln!(
            s,
            "{:>4} {:<16} {:>+9.4} {:>8.4} {:>8.2}% {:>8.1}  {verdict}",
            d.dim,
            d.name.as_deref().unwrap_or(""),
            d.mean,
            d.std,
            d.within_3 * 100.0,
            d.episode_deviation,
        );
    }
    let _ = writeln!(
        s,
        "episode: the widest gap, in spreads, that sets an episode apart from the others (an outlier from {})",
        crate::validate::OUTLIER_GAP
    );
    let failed = r.dims.iter().filter(|d| !d.pass).count();
    let heavy = r.dims.iter().filter(|d| d.heavy_tailed).count();
    if !r.outlier_episodes.is_empty() {
        let _ = writeln!(
            s,
            "outlier episodes: {:?}; `act-data validate DATASET --fix OUT --reject-outliers` writes a copy without them",
            r.outlier_episodes
        );
    }
    let _ = writeln!(
        s,
        "{}",
        match (r.pass, heavy) {
            (true, 0) => "PASS".to_string(),
            (true, h) => format!("PASS ({h} heavy-tailed dimensions, kept: see their notes)"),
            (false, _) => format!("FAIL ({failed} of {} dimensions)", r.dims.len()),
        }
    );
    s
}

/// Writes the sample of frame `index` and returns a summary of what it holds.
pub fn write_sample(
    ds: &LeRobotDataset,
    index: usize,
    cfg: &ChunkConfig,
    out: &Path,
) -> Result<String> {
    let frames = DirectFrames::new(ds, None);
    let sample = build_sample(ds, &frames, index, cfg)?;
    let task = task_of(ds, index);
    write_safetensors(out, &sample, task)?;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "wrote {} (frame {index}, task {:?})",
        out.display(),
        task.unwrap_or("")
    );
    for (k, t) in &sample {
        let dtype = match &t.data {
            HostData::F32(_) => "f32",
            HostData::I64(_) => "i64",
            HostData::Bool(v) if k.ends_with("_is_pad") => {
                let pads = v.iter().filter(|&&b| b).count();
                let _ = writeln!(s, "  {k:<40} bool {:?} ({pads} padded)", t.shape);
                continue;
            }
            HostData::Bool(_) => "bool",
        };
        let _ = writeln!(s, "  {k:<40} {dtype}  {:?}", t.shape);
    }
    Ok(s)
}

/// Where `act-data audit` leaves its report: beside the dataset, `DATASET.audit.json`.
pub fn beside(root: &Path, suffix: &str) -> std::path::PathBuf {
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    root.with_file_name(format!("{name}.{suffix}"))
}

fn pretty<T: serde::Serialize>(v: &T) -> Result<String> {
    serde_json::to_string_pretty(v).map_err(|e| crate::DataError::Invalid(e.to_string()))
}

/// `act-data audit`: prints the table (or JSON), writes the report beside the dataset and, with
/// `fix`, the repaired dataset with its repair report beside it. Returns whether an episode was
/// flagged and left unfixed.
pub fn audit(
    ds: &LeRobotDataset,
    cfg: &crate::audit::AuditConfig,
    json: bool,
    fix: Option<&Path>,
    resample: Option<f64>,
) -> Result<bool> {
    let report = crate::audit::audit_dataset(ds, cfg);
    let path = beside(&ds.root, "audit.json");
    match crate::error::write_atomic(&path, pretty(&report)?.as_bytes()) {
        Ok(()) => tracing::info!("audit report: {}", path.display()),
        Err(e) => tracing::warn!("could not write the audit report: {e}"),
    }
    if json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.table());
    }
    let Some(out) = fix else {
        return Ok(report.episodes.iter().any(|a| !a.flags.is_empty()));
    };
    let (repair, _) = crate::repair::repair(ds, out, cfg, resample)?;
    let rpath = beside(out, "repair.json");
    crate::error::write_atomic(&rpath, pretty(&repair)?.as_bytes())?;
    if !json {
        for e in &repair.episodes {
            let what = match &e.outcome {
                crate::repair::Outcome::Kept => "kept".to_string(),
                crate::repair::Outcome::Repaired { inserted } => {
                    format!("repaired (filled frames {inserted:?})")
                }
                crate::repair::Outcome::Resampled {
                    from_frames,
                    to_frames,
                } => {
                    format!("resampled {from_frames} -> {to_frames} frames")
                }
                crate::repair::Outcome::Rejected { reason } => format!("rejected: {reason}"),
            };
            println!("episode {:>4}: {what}", e.episode_index);
        }
        println!(
            "wrote {} at {} Hz: {} kept, {} repaired, {} resampled, {} rejected; report {}",
            repair.output.display(),
            repair.fps,
            repair.kept,
            repair.repaired,
            repair.resampled,
            repair.rejected,
            rpath.display()
        );
    }
    Ok(false)
}

/// `act-data convert --from aloha-hdf5`, from the act-data binary: each file is read through
/// its own `read-hdf5` command, in a process of its own.
#[cfg(feature = "hdf5")]
pub fn convert_aloha(
    input: &Path,
    output: &Path,
    fps: Option<f64>,
    task: String,
    png: bool,
) -> Result<String> {
    let cfg = crate::aloha::ConvertConfig {
        fps,
        task,
        image_storage: if png {
            crate::writer::ImageStorage::Png
        } else {
            crate::writer::ImageStorage::Video
        },
        // Each file in a process of its own: libhdf5 can crash on a damaged file.
        reader: std::env::current_exe().ok(),
    };
    let r = crate::aloha::convert(input, output, &cfg)?;
    Ok(format!(
        "wrote {}: {} episodes, {} frames at {} fps, cameras {:?}{}\n",
        r.output.display(),
        r.episodes,
        r.frames,
        r.fps,
        r.cameras,
        r.sim.map(|s| format!(", sim={s}")).unwrap_or_default()
    ))
}

#[cfg(not(feature = "hdf5"))]
pub fn convert_aloha(_: &Path, _: &Path, _: Option<f64>, _: String, _: bool) -> Result<String> {
    Err(crate::DataError::Invalid(
        "act-data was built without the `hdf5` feature; rebuild with it (needs libhdf5-dev)".into(),
    ))
}

fn to_json_line(v: &impl serde::Serialize) -> Result<String> {
    Ok(
        serde_json::to_string_pretty(v).map_err(|e| crate::DataError::Invalid(e.to_string()))?
            + "\n",
    )
}

/// What `act-data convert --from rlds` prints.
pub fn rlds_import_summary(r: &crate::rlds::ImportReport, json: bool) -> Result<String> {
    if json {
        return to_json_line(r);
    }
    let mut s = format!(
        "wrote {}: {} episodes, {} frames at {} fps, from RLDS `{}` {} split `{}` ({} shards)\n",
        r.output.display(),
        r.episodes,
        r.frames,
        r.fps,
        r.name,
        r.version,
        r.split,
        r.shards.len()
    );
    for (k, f) in &r.mapping {
        let _ = writeln!(s, "  {k:<40} -> {f}");
    }
    if !r.skipped.is_empty() {
        let _ = writeln!(
            s,
            "  not imported: {} (--map KEY=FEATURE imports one)",
            r.skipped.join(", ")
        );
    }
    Ok(s)
}

/// What `act-data export --to rlds` prints.
pub fn rlds_export_summary(r: &crate::rlds::ExportReport, json: bool) -> Result<String> {
    if json {
        return to_json_line(r);
    }
    let mut s = format!(
        "wrote {}: RLDS `{}` {}, {} episodes, {} frames, {} shards, {:.1} MB\n",
        r.output.display(),
        r.name,
        r.version,
        r.episodes,
        r.frames,
        r.shards.len(),
        r.bytes as f64 / (1024.0 * 1024.0)
    );
    for (f, k) in &r.mapping {
        let _ = writeln!(s, "  {f:<40} -> {k}");
    }
    if !r.skipped.is_empty() {
        let _ = writeln!(s, "  not exported: {}", r.skipped.join(", "));
    }
    Ok(s)
}

/// `act-data topics`: every bag of INPUT with its topics.
pub fn topics(input: &Path, json: bool) -> Result<String> {
    let mut all = Vec::new();
    for path in crate::rosbag::bag_paths(input)? {
        let bag = crate::rosbag::Bag::open(&path)?;
        let topics = crate::rosbag::topics(&bag)?;
        all.push((path, bag.storage, topics));
    }
    if json {
        let v: Vec<serde_json::Value> = all
            .iter()
            .map(|(p, s, t)| json!({"bag": p, "storage": s, "topics": t}))
            .collect();
        return to_json_line(&v);
    }
    let mut s = String::new();
    for (path, storage, topics) in &all {
        let _ = writeln!(s, "{} ({storage})", path.display());
        let _ = writeln!(
            s,
            "  {:<36} {:<34} {:>8} {:>9} {:>9}  header",
            "topic", "type", "messages", "rate Hz", "span s"
        );
        for t in topics {
            let _ = writeln!(
                s,
                "  {:<36} {:<34} {:>8} {:>9.2} {:>9.2}  {}{}",
                t.topic,
                t.msgtype,
                t.messages,
                t.rate_hz,
                t.end_s - t.start_s,
                if t.header { "yes" } else { "no" },
                if t.supported {
                    ""
                } else {
                    "  (cannot be mapped)"
                }
            );
        }
    }
    Ok(s)
}

/// What `act-data convert --from rosbag` prints; the report also goes beside the dataset as
/// `OUT.convert.json`.
pub fn rosbag_import_summary(r: &crate::rosbag::ImportReport, json: bool) -> Result<String> {
    let path = beside(&r.output, "convert.json");
    crate::error::write_atomic(&path, pretty(r)?.as_bytes())?;
    if json {
        return to_json_line(r);
    }
    let mut s = format!(
        "wrote {}: {} episodes, {} frames at {} fps, from {} bags\n",
        r.output.display(),
        r.episodes,
        r.frames,
        r.fps,
        r.bags.len()
    );
    for m in &r.mapping {
        let topic = match &m.field {
            Some(f) => format!("{}.{f}", m.topic),
            None => m.topic.clone(),
        };
        let stamp = match m.stamp {
            crate::rosbag::TimeSource::Header => "header stamps",
            crate::rosbag::TimeSource::Log => "log times",
        };
        let _ = writeln!(s, "  {topic:<40} -> {:<32} ({stamp})", m.feature);
    }
    for d in &r.dropped {
        let _ = writeln!(
            s,
            "  dropped: episode {} ({}): {} had no message within {:.1} ms at {} frames ({})",
            d.episode,
            d.bag.display(),
            d.topic,
            r.max_gap_s * 1e3,
            d.frames.len(),
            crate::clock::runs_text(&d.frames)
        );
    }
    for (b, why) in &r.skipped {
        let _ = writeln!(s, "  skipped {}: {why}", b.display());
    }
    let _ = writeln!(s, "  report: {}", path.display());
    Ok(s)
}

/// What `act-data convert --from numpy` prints.
pub fn numpy_import_summary(r: &crate::numpy::ImportReport, json: bool) -> Result<String> {
    if json {
        return to_json_line(r);
    }
    let mut s = format!(
        "wrote {}: {} episodes, {} frames at {} fps, from {} .npz files\n",
        r.output.display(),
        r.episodes,
        r.frames,
        r.fps,
        r.files.len()
    );
    for (a, f) in &r.mapping {
        let _ = writeln!(s, "  {a:<40} -> {f}");
    }
    if !r.skipped.is_empty() {
        let _ = writeln!(
            s,
            "  not imported: {} (--map ARRAY=FEATURE imports one)",
            r.skipped.join(", ")
        );
    }
    Ok(s)
}
