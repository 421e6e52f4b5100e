//! Writing LeRobot v3.0 datasets from episodes held in memory (the simulator recorder and the HDF5
//! importer use this). Same files, columns and path templates as LeRobot's writer, and the same
//! sharding rule: an episode goes to a new data file when the current one would pass
//! `data_files_size_in_mb`, to a new video file when the current one would pass
//! `video_files_size_in_mb`; file indices roll into a new chunk every `chunks_size` files.
//!
//! Everything is written under a temporary sibling directory that is renamed into place by
//! [`DatasetWriter::finish`], so a crash never leaves a half-written dataset at the destination.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use indexmap::IndexMap;
use parquet::arrow::ArrowWriter;
use serde_json::json;

use crate::audit::{AuditConfig, AuditReport};
use crate::chunk::ChunkConfig;
use crate::error::{DataError, Result, write_atomic};
use crate::info::{
    DATA_PATH_V30, DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_FILE_SIZE_MB, DEFAULT_VIDEO_FILE_SIZE_MB,
    DatasetInfo, Dtype, Feature, V30, VIDEO_PATH_V30, json_number,
};
use crate::stats::{CameraStats, DatasetStats, FeatureStats, QUANTILES, column_stats};
use crate::video::{self, Codec};

/// How camera features are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageStorage {
    /// One mp4 per camera per file shard, episodes concatenated (LeRobot's default).
    #[default]
    Video,
    /// PNG bytes inside the data parquet (LeRobot's `image` dtype).
    Png,
}

#[derive(Debug, Clone)]
pub struct WriterConfig {
    pub fps: f64,
    pub robot_type: Option<String>,
    /// The dataset's own features (state, action, cameras, ...), in order; the bookkeeping columns
    /// (timestamp, frame_index, ...) are added. Cameras are given with dtype `video` or `image`;
    /// `image_storage` decides how they are stored.
    pub features: IndexMap<String, Feature>,
    pub image_storage: ImageStorage,
    pub codec: Codec,
    pub chunks_size: usize,
    pub data_files_size_in_mb: f64,
    pub video_files_size_in_mb: f64,
    /// The chunking the dataset card recommends (LeRobot ACT's defaults).
    pub chunk: ChunkConfig,
    /// What was done to the data, for the dataset card (where it came from, what was fixed).
    pub notes: Vec<String>,
}

impl WriterConfig {
    pub fn new(fps: f64, features: IndexMap<String, Feature>) -> Self {
        Self {
            fps,
            robot_type: None,
            features,
            image_storage: ImageStorage::Video,
            codec: Codec::Av1,
            chunks_size: DEFAULT_CHUNKS_SIZE,
            data_files_size_in_mb: DEFAULT_DATA_FILE_SIZE_MB,
            video_files_size_in_mb: DEFAULT_VIDEO_FILE_SIZE_MB,
            chunk: ChunkConfig::default(),
            notes: Vec::new(),
        }
    }
}

/// One episode in memory.
#[derive(Debug, Clone, Default)]
pub struct EpisodeData {
    /// The task of every frame (LeRobot allows one per frame; most episodes have one).
    pub tasks: Vec<String>,
    /// Numeric features, row-major `[length * dim]`.
    pub numeric: BTreeMap<String, Vec<f32>>,
    /// Camera frames, packed RGB24 `[length * H * W * 3]`.
    pub images: BTreeMap<String, Vec<u8>>,
    /// Per-frame timestamps in seconds; `frame_index / fps` when None.
    pub timestamps: Option<Vec<f32>>,
}

impl EpisodeData {
    pub fn len(&self) -> usize {
        self.tasks.len()
    }
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }
}

/// A shard file in progress.
struct DataShard {
    chunk: usize,
    file: usize,
    path: PathBuf,
    writer: ArrowWriter<File>,
    frames: usize,
}

struct VideoShard {
    chunk: usize,
    file: usize,
    /// Per-episode temporary mp4s, concatenated when the shard closes.
    parts: Vec<PathBuf>,
    bytes: u64,
    duration_s: f64,
}

pub struct DatasetWriter {
    dest: PathBuf,
    tmp: tempfile::TempDir,
    config: WriterConfig,
    features: IndexMap<String, Feature>,
    schema: Arc<Schema>,
    tasks: Vec<String>,
    episode_rows: Vec<EpisodeRow>,
    total_frames: usize,
    data: Option<DataShard>,
    videos: BTreeMap<String, VideoShard>,
    numeric_all: BTreeMap<String, Vec<f32>>,
    bookkeeping: BTreeMap<&'static str, Vec<f32>>,
    camera_stats: BTreeMap<String, CameraStats>,
    source_gaps: Vec<crate::audit::SourceGap>,
}

/// The episode table's columns for one episode, before they become parquet.
struct EpisodeRow {
    episode_index: usize,
    tasks: Vec<String>,
    length: usize,
    data: (usize, usize),
    from: usize,
    videos: BTreeMap<String, (usize, usize, f64, f64)>,
    stats: BTreeMap<String, FeatureStats>,
}

fn next_file(chunk: usize, file: usize, chunks_size: usize) -> (usize, usize) {
    if file + 1 >= chunks_size {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

const MB: f64 = 1024.0 * 1024.0;

impl DatasetWriter {
    /// Starts a dataset that will appear at `dest` when finished. `dest` must not exist.
    pub fn create(dest: impl AsRef<Path>, config: WriterConfig) -> Result<Self> {
        let dest = dest.as_ref().to_path_buf();
        if dest.exists() {
            return Err(DataError::Invalid(format!(
                "{} already exists; act-data never overwrites a dataset",
                dest.display()
            )));
        }
        if !(config.fps.is_finite() && config.fps > 0.0) {
            return Err(DataError::Invalid(format!(
                "fps {} must be positive",
                config.fps
            )));
        }
        let parent = crate::error::create_parent(&dest)?;
        let tmp = tempfile::Builder::new()
            .prefix(".act-data-writing-")
            .tempdir_in(parent)
            .map_err(|e| DataError::io(parent, e))?;
        let mut features = IndexMap::new();
        for (k, f) in &config.features {
            let mut f = f.clone();
            if f.dtype.is_visual() {
                if f.hwc().is_none() || f.shape.get(2) != Some(&3) {
                    return Err(DataError::Invalid(format!(
                        "camera `{k}`: shape {:?} must be [H, W, 3]",
                        f.shape
                    )));
                }
                f.names = json!(["height", "width", "channels"]);
                f.dtype = match config.image_storage {
                    ImageStorage::Video => Dtype::Video,
                    ImageStorage::Png => Dtype::Image,
                };
                if f.dtype == Dtype::Video {
                    f.info = Some(json!({
                        "video.height": f.shape[0],
                        "video.width": f.shape[1],
                        "video.codec": config.codec.info_name(),
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": json_number(config.fps),
                        "video.channels": 3,
                        "has_audio": false,
                    }));
                }
            } else if !matches!(f.dtype, Dtype::Float32 | Dtype::Int64 | Dtype::Bool) {
                return Err(DataError::Invalid(format!(
                    "feature `{k}`: dtype {:?} is not supported by the writer (float32, int64, bool, image, video)",
                    f.dtype
                )));
            }
            features.insert(k.clone(), f);
        }
        for (k, dt) in [
            ("timestamp", Dtype::Float32),
            ("frame_index", Dtype::Int64),
            ("episode_index", Dtype::Int64),
            ("index", Dtype::Int64),
            ("task_index", Dtype::Int64),
        ] {
            features.insert(k.into(), Feature::new(dt, &[1]));
        }
        let schema = Arc::new(data_schema(&features));
        Ok(Self {
            dest,
            tmp,
            config,
            features,
            schema,
            tasks: Vec::new(),
            episode_rows: Vec::new(),
            total_frames: 0,
            data: None,
            videos: BTreeMap::new(),
            numeric_all: BTreeMap::new(),
            bookkeeping: BTreeMap::new(),
            camera_stats: BTreeMap::new(),
            source_gaps: Vec::new(),
        })
    }

    fn root(&self) -> &Path {
        self.tmp.path()
    }

    fn task_index(&mut self, task: &str) -> usize {
        match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.tasks.len() - 1
            }
        }
    }

    fn check_episode(&self, ep: &EpisodeData, e: usize) -> Result<()> {
        let n = ep.len();
        let bad =
            |field: &str, msg: String| DataError::Invalid(format!("episode {e}, `{field}`: {msg}"));
        if n == 0 {
            return Err(bad(
                "tasks",
                "an episode needs at least one frame (one task per frame)".into(),
            ));
        }
        for (k, f) in &self.config.features {
            if f.dtype.is_visual() {
                let img = ep
                    .images
                    .get(k)
                    .ok_or_else(|| bad(k, "camera frames missing".into()))?;
                let want = n * f.numel();
                if img.len() != want {
                    return Err(bad(
                        k,
                        format!(
                            "{} bytes, expected {n} frames of {:?} = {want}",
                            img.len(),
                            f.shape
                        ),
                    ));
                }
            } else {
                let v = ep
                    .numeric
                    .get(k)
                    .ok_or_else(|| bad(k, "values missing".into()))?;
                if v.len() != n * f.numel() {
                    return Err(bad(
                        k,
                        format!(
                            "{} values, expected {n} frames x {} = {}",
                            v.len(),
                            f.numel(),
                            n * f.numel()
                        ),
                    ));
                }
                if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                    return Err(bad(
                        k,
                        format!(
                            "non-finite value {} at frame {}, dimension {}",
                            v[p],
                            p / f.numel(),
                            p % f.numel()
                        ),
                    ));
                }
            }
        }
        for k in ep.numeric.keys().chain(ep.images.keys()) {
            if !self.config.features.contains_key(k) {
                return Err(bad(k, "not a feature of this dataset".into()));
            }
        }
        if let Some(ts) = &ep.timestamps {
            if ts.len() != n {
                return Err(bad(
                    "timestamp",
                    format!("{} values for {n} frames", ts.len()),
                ));
            }
            if let Some(i) = (0..n).find(|&i| !ts[i].is_finite() || (i > 0 && ts[i] <= ts[i - 1])) {
                return Err(bad(
                    "timestamp",
                    format!(
                        "not finite and increasing at frame {i}: {:?}",
                        &ts[i.saturating_sub(1)..=i]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Frames a source stream had no sample for (an importer that resampled streams onto the
    /// dataset's clock): the card's temporal audit lists them.
    pub fn add_source_gaps(&mut self, gaps: Vec<crate::audit::SourceGap>) {
        self.source_gaps.extend(gaps);
    }

    /// Replaces the card's processing notes (an importer knows them only once every episode is in).
    pub fn set_notes(&mut self, notes: Vec<String>) {
        self.config.notes = notes;
    }

    /// Adds one episode: its rows go to the current data file, its frames to the current video
    /// files (or into the parquet as PNG).
    pub fn add_episode(&mut self, ep: EpisodeData) -> Result<()> {
        let e = self.episode_rows.len();
        self.check_episode(&ep, e)?;
        let n = ep.len();
        let from = self.total_frames;
        let task_idx: Vec<i64> = ep.tasks.iter().map(|t| self.task_index(t) as i64).collect();
        let timestamps: Vec<f32> = ep.timestamps.clone().unwrap_or_else(|| {
            (0..n)
                .map(|i| (i as f64 / self.config.fps) as f32)
                .collect()
        });

        // Episode statistics (LeRobot stores them in the episode table too).
        let mut stats = BTreeMap::new();
        for (k, f) in &self.config.features {
            if f.dtype.is_visual() {
                let (h, w, _) = f.hwc().unwrap_or((0, 0, 0));
                let mut one = CameraStats::new(h, w);
                one.add_episode(&ep.images[k], n);
                stats.insert(k.clone(), one.finish());
                self.camera_stats
                    .entry(k.clone())
                    .or_insert_with(|| CameraStats::new(h, w))
                    .add_episode(&ep.images[k], n);
            } else {
                let v = &ep.numeric[k];
                stats.insert(k.clone(), column_stats(v, f.numel(), f.shape.clone()));
                self.numeric_all
                    .entry(k.clone())
                    .or_default()
                    .extend_from_slice(v);
            }
        }
        let frame_index: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let index: Vec<f32> = (from..from + n).map(|i| i as f32).collect();
        let ep_idx = vec![e as f32; n];
        let task_f: Vec<f32> = task_idx.iter().map(|&t| t as f32).collect();
        for (k, v) in [
            ("timestamp", &timestamps),
            ("frame_index", &frame_index),
            ("episode_index", &ep_idx),
            ("index", &index),
            ("task_index", &task_f),
        ] {
            stats.insert(k.to_string(), column_stats(v, 1, vec![1]));
            self.bookkeeping.entry(k).or_default().extend_from_slice(v);
        }

        let batch = self.episode_batch(&ep, e, from, &timestamps, &task_idx)?;
        let data = self.write_data(&batch)?;
        let mut videos = BTreeMap::new();
        if self.config.image_storage == ImageStorage::Video {
            let cams: Vec<(String, Feature)> = self
                .config
                .features
                .iter()
                .filter(|(_, f)| f.dtype.is_visual())
                .map(|(k, f)| (k.clone(), f.clone()))
                .collect();
            for (k, f) in cams {
                let (h, w, _) = f.hwc().unwrap_or((0, 0, 0));
                videos.insert(k.clone(), self.write_video(&k, &ep.images[&k], n, h, w)?);
            }
        }
        let mut tasks: Vec<String> = Vec::new();
        for t in &ep.tasks {
            if !tasks.contains(t) {
                tasks.push(t.clone());
            }
        }
        self.episode_rows.push(EpisodeRow {
            episode_index: e,
            tasks,
            length: n,
            data,
            from,
            videos,
            stats,
        });
        self.total_frames += n;
        Ok(())
    }

    fn episode_batch(
        &self,
        ep: &EpisodeData,
        e: usize,
        from: usize,
        ts: &[f32],
        task_idx: &[i64],
    ) -> Result<RecordBatch> {
        let n = ep.len();
        let mut cols: Vec<ArrayRef> = Vec::new();
        for (k, f) in &self.features {
            let col: ArrayRef = match k.as_str() {
                "timestamp" => Arc::new(Float32Array::from(ts.to_vec())),
                "frame_index" => Arc::new(Int64Array::from_iter_values(0..n as i64)),
                "episode_index" => Arc::new(Int64Array::from(vec![e as i64; n])),
                "index" => Arc::new(Int64Array::from_iter_values(from as i64..(from + n) as i64)),
                "task_index" => Arc::new(Int64Array::from(task_idx.to_vec())),
                _ if f.dtype == Dtype::Video => continue,
                _ if f.dtype == Dtype::Image => {
                    let (h, w, _) = f.hwc().unwrap_or((0, 0, 0));
                    let frame = h * w * 3;
                    let pngs: Vec<Vec<u8>> = ep.images[k]
                        .chunks_exact(frame)
                        .map(|c| video::encode_png(c, h, w))
                        .collect();
                    let bytes = BinaryArray::from_iter_values(pngs.iter());
                    let paths =
                        StringArray::from_iter_values((0..n).map(|i| format!("frame-{i:06}.png")));
                    Arc::new(StructArray::new(
                        image_fields(),
                        vec![Arc::new(bytes), Arc::new(paths)],
                        None,
                    ))
                }
                _ => numeric_array(&ep.numeric[k], f),
            };
            cols.push(col);
        }
        RecordBatch::try_new(self.schema.clone(), cols)
            .map_err(|e| DataError::Invalid(format!("episode {e}: {e}")))
    }

    fn write_data(&mut self, batch: &RecordBatch) -> Result<(usize, usize)> {
        let n = batch.num_rows();
        let limit = self.config.data_files_size_in_mb;
        let roll = match &self.data {
            None => None,
            Some(s) => {
                let size = s.writer.bytes_written() as f64 / MB;
                let per_frame = if s.frames > 0 {
                    size / s.frames as f64
                } else {
                    0.0
                };
                (size + per_frame * n as f64 >= limit)
                    .then(|| next_file(s.chunk, s.file, self.config.chunks_size))
            }
        };
        if let Some((chunk, file)) = roll {
            self.close_data()?;
            self.open_data(chunk, file)?;
        } else if self.data.is_none() {
            self.open_data(0, 0)?;
        }
        let s = self
            .data
            .as_mut()
            .ok_or_else(|| DataError::Invalid("no data shard".into()))?;
        s.writer
            .write(batch)
            .map_err(|e| DataError::parquet_write(&s.path, e))?;
        // One row group per episode, as LeRobot's writer does; also makes bytes_written current.
        s.writer
            .flush()
            .map_err(|e| DataError::parquet_write(&s.path, e))?;
        s.frames += n;
        Ok((s.chunk, s.file))
    }

    fn open_data(&mut self, chunk: usize, file: usize) -> Result<()> {
        let rel = crate::info::fill_template(
            DATA_PATH_V30,
            &[("chunk_index", chunk), ("file_index", file)],
            None,
        );
        let path = self.root().join(rel);
        let dir = path.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        let f = File::create(&path).map_err(|e| DataError::io(&path, e))?;
        let props = parquet::file::properties::WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .build();
        let writer = ArrowWriter::try_new(f, self.schema.clone(), Some(props))
            .map_err(|e| DataError::parquet_write(&path, e))?;
        self.data = Some(DataShard {
            chunk,
            file,
            path,
            writer,
            frames: 0,
        });
        Ok(())
    }

    fn close_data(&mut self) -> Result<()> {
        if let Some(s) = self.data.take() {
            s.writer
                .close()
                .map_err(|e| DataError::parquet_write(&s.path, e))?;
        }
        Ok(())
    }

    fn write_video(
        &mut self,
        key: &str,
        frames: &[u8],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<(usize, usize, f64, f64)> {
        let parts_dir = self.root().join(".parts");
        let part = parts_dir.join(format!("{}-{}.mp4", key, self.episode_rows.len()));
        video::encode_frames(&part, frames, h, w, self.config.fps, self.config.codec)?;
        let bytes = std::fs::metadata(&part)
            .map_err(|e| DataError::io(&part, e))?
            .len();
        let duration = n as f64 / self.config.fps;
        let limit = self.config.video_files_size_in_mb;
        let roll = self.videos.get(key).map(|s| {
            ((s.bytes + bytes) as f64 / MB >= limit)
                .then(|| next_file(s.chunk, s.file, self.config.chunks_size))
        });
        match roll {
            None => {
                self.videos.insert(
                    key.to_string(),
                    VideoShard {
                        chunk: 0,
                        file: 0,
                        parts: vec![],
                        bytes: 0,
                        duration_s: 0.0,
                    },
                );
            }
            Some(Some((chunk, file))) => {
                self.close_video(key)?;
                self.videos.insert(
                    key.to_string(),
                    VideoShard {
                        chunk,
                        file,
                        parts: vec![],
                        bytes: 0,
                        duration_s: 0.0,
                    },
                );
            }
            Some(None) => {}
        }
        let s = self
            .videos
            .get_mut(key)
            .ok_or_else(|| DataError::Invalid("no video shard".into()))?;
        let from = s.duration_s;
        s.parts.push(part);
        s.bytes += bytes;
        s.duration_s += duration;
        Ok((s.chunk, s.file, from, from + duration))
    }

    fn close_video(&mut self, key: &str) -> Result<()> {
        let Some(s) = self.videos.remove(key) else {
            return Ok(());
        };
        let rel = crate::info::fill_template(
            VIDEO_PATH_V30,
            &[("chunk_index", s.chunk), ("file_index", s.file)],
            Some(key),
        );
        let path = self.root().join(rel);
        video::concat_mp4(&s.parts, &path)?;
        for p in &s.parts {
            let _ = std::fs::remove_file(p);
        }
        Ok(())
    }

    /// Writes the metadata (info.json, tasks, episodes, stats.json) and the dataset card
    /// (README.md), then
    /// renames the dataset into place. Returns its path.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.episode_rows.is_empty() {
            return Err(DataError::Invalid("no episodes were added".into()));
        }
        self.close_data()?;
        let keys: Vec<String> = self.videos.keys().cloned().collect();
        for k in keys {
            self.close_video(&k)?;
        }
        let root = self.root().to_path_buf();
        let _ = std::fs::remove_dir_all(root.join(".parts"));
        let info = self.info();
        let text =
            serde_json::to_string_pretty(&info).map_err(|e| DataError::Invalid(e.to_string()))?;
        write_atomic(&root.join("meta/info.json"), text.as_bytes())?;
        let stats = self.global_stats();
        stats.save(&root.join("meta/stats.json"))?;
        let card = crate::card::render(
            &info,
            &stats,
            &self.audit(),
            &self.config.chunk,
            &self.tasks,
            &self.config.notes,
        );
        write_atomic(&root.join("README.md"), card.as_bytes())?;
        crate::table::write_parquet(&root.join("meta/tasks.parquet"), &tasks_batch(&self.tasks)?)?;
        crate::table::write_parquet(
            &root.join("meta/episodes/chunk-000/file-000.parquet"),
            &self.episodes_batch()?,
        )?;
        // Only now does the dataset appear at its destination.
        let kept = self.tmp.keep();
        std::fs::rename(&kept, &self.dest).map_err(|e| DataError::io(&self.dest, e))?;
        Ok(self.dest)
    }

    /// The temporal audit of what was written, for the dataset card.
    fn audit(&self) -> AuditReport {
        let ts = self
            .bookkeeping
            .get("timestamp")
            .map(Vec::as_slice)
            .unwrap_or(&[]);
        let episodes: Vec<Vec<f64>> = self
            .episode_rows
            .iter()
            .map(|r| {
                ts[r.from..r.from + r.length]
                    .iter()
                    .map(|&t| t as f64)
                    .collect()
            })
            .collect();
        let cfg = AuditConfig {
            expected_fps: self.config.fps,
            expected_frames: None,
        };
        let mut report = crate::audit::audit_timestamps(&episodes, &cfg);
        report.source_gaps = self.source_gaps.clone();
        report
    }

    fn global_stats(&self) -> DatasetStats {
        let mut out = BTreeMap::new();
        for (k, f) in &self.config.features {
            if f.dtype.is_visual() {
                if let Some(c) = self.camera_stats.get(k) {
                    out.insert(k.clone(), c.finish());
                }
            } else if let Some(v) = self.numeric_all.get(k) {
                out.insert(k.clone(), column_stats(v, f.numel(), f.shape.clone()));
            }
        }
        for (k, v) in &self.bookkeeping {
            out.insert(k.to_string(), column_stats(v, 1, vec![1]));
        }
        DatasetStats(out)
    }

    fn info(&self) -> DatasetInfo {
        let n_eps = self.episode_rows.len();
        DatasetInfo {
            codebase_version: V30.into(),
            robot_type: self.config.robot_type.clone(),
            total_episodes: n_eps,
            total_frames: self.total_frames,
            total_tasks: self.tasks.len(),
            total_videos: None,
            total_chunks: None,
            chunks_size: self.config.chunks_size,
            data_files_size_in_mb: Some(self.config.data_files_size_in_mb),
            video_files_size_in_mb: Some(self.config.video_files_size_in_mb),
            fps: self.config.fps,
            splits: BTreeMap::from([("train".to_string(), format!("0:{n_eps}"))]),
            data_path: DATA_PATH_V30.into(),
            video_path: self
                .features
                .values()
                .any(|f| f.dtype == Dtype::Video)
                .then(|| VIDEO_PATH_V30.into()),
            features: self.features.clone(),
        }
    }

    fn episodes_batch(&self) -> Result<RecordBatch> {
        let rows = &self.episode_rows;
        let mut fields: Vec<Field> = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let int = |name: &str, v: Vec<i64>, fields: &mut Vec<Field>, cols: &mut Vec<ArrayRef>| {
            fields.push(Field::new(name, DataType::Int64, true));
            cols.push(Arc::new(Int64Array::from(v)));
        };
        int(
            "episode_index",
            rows.iter().map(|r| r.episode_index as i64).collect(),
            &mut fields,
            &mut cols,
        );
        let tasks: Vec<Vec<Option<String>>> = rows
            .iter()
            .map(|r| r.tasks.iter().cloned().map(Some).collect())
            .collect();
        let (tf, ta) = string_list("tasks", &tasks);
        fields.push(tf);
        cols.push(ta);
        int(
            "length",
            rows.iter().map(|r| r.length as i64).collect(),
            &mut fields,
            &mut cols,
        );
        int(
            "data/chunk_index",
            rows.iter().map(|r| r.data.0 as i64).collect(),
            &mut fields,
            &mut cols,
        );
        int(
            "data/file_index",
            rows.iter().map(|r| r.data.1 as i64).collect(),
            &mut fields,
            &mut cols,
        );
        int(
            "dataset_from_index",
            rows.iter().map(|r| r.from as i64).collect(),
            &mut fields,
            &mut cols,
        );
        int(
            "dataset_to_index",
            rows.iter().map(|r| (r.from + r.length) as i64).collect(),
            &mut fields,
            &mut cols,
        );
        let vkeys: Vec<String> = rows[0].videos.keys().cloned().collect();
        for k in &vkeys {
            int(
                &format!("videos/{k}/chunk_index"),
                rows.iter().map(|r| r.videos[k].0 as i64).collect(),
                &mut fields,
                &mut cols,
            );
            int(
                &format!("videos/{k}/file_index"),
                rows.iter().map(|r| r.videos[k].1 as i64).collect(),
                &mut fields,
                &mut cols,
            );
            for (name, pick) in [("from_timestamp", 2usize), ("to_timestamp", 3)] {
                fields.push(Field::new(
                    format!("videos/{k}/{name}"),
                    DataType::Float64,
                    true,
                ));
                cols.push(Arc::new(Float64Array::from(
                    rows.iter()
                        .map(|r| {
                            if pick == 2 {
                                r.videos[k].2
                            } else {
                                r.videos[k].3
                            }
                        })
                        .collect::<Vec<_>>(),
                )));
            }
        }
        for k in rows[0].stats.keys() {
            let shape = rows[0].stats[k].shape.clone();
            let mut stat_col = |name: &str, get: &dyn Fn(&FeatureStats) -> Vec<f64>| {
                let (f, a) = nested_f64(
                    &format!("stats/{k}/{name}"),
                    &rows.iter().map(|r| get(&r.stats[k])).collect::<Vec<_>>(),
                    &shape,
                );
                fields.push(f);
                cols.push(a);
            };
            stat_col("min", &|s| s.min.clone());
            stat_col("max", &|s| s.max.clone());
            stat_col("mean", &|s| s.mean.clone());
            stat_col("std", &|s| s.std.clone());
            let counts: Vec<Vec<Option<i64>>> = rows
                .iter()
                .map(|r| vec![Some(r.stats[k].count as i64)])
                .collect();
            let (f, a) = int_list(&format!("stats/{k}/count"), &counts);
            fields.push(f);
            cols.push(a);
            for (_, q) in QUANTILES {
                let (f, a) = nested_f64(
                    &format!("stats/{k}/{q}"),
                    &rows
                        .iter()
                        .map(|r| r.stats[k].quantiles.get(q).cloned().unwrap_or_default())
                        .collect::<Vec<_>>(),
                    &shape,
                );
                fields.push(f);
                cols.push(a);
            }
        }
        fields.push(Field::new(
            "meta/episodes/chunk_index",
            DataType::Int64,
            true,
        ));
        cols.push(Arc::new(Int64Array::from(vec![0i64; rows.len()])));
        fields.push(Field::new(
            "meta/episodes/file_index",
            DataType::Int64,
            true,
        ));
        cols.push(Arc::new(Int64Array::from(vec![0i64; rows.len()])));
        RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
            .map_err(|e| DataError::Invalid(format!("episode table: {e}")))
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn arrow_type(f: &Feature) -> DataType {
    let scalar = match f.dtype {
        Dtype::Int64 => DataType::Int64,
        Dtype::Bool => DataType::Boolean,
        _ => DataType::Float32,
    };
    if f.shape == [1] {
        scalar
    } else {
        DataType::FixedSizeList(
            Arc::new(Field::new("element", scalar, true)),
            f.numel() as i32,
        )
    }
}

/// The data parquet schema, with the `huggingface` metadata HF datasets (and so LeRobot) reads.
fn data_schema(features: &IndexMap<String, Feature>) -> Schema {
    let mut fields = Vec::new();
    let mut hf = serde_json::Map::new();
    for (k, f) in features {
        let value = |dt: Dtype| json!({"dtype": match dt { Dtype::Int64 => "int64", Dtype::Bool => "bool", _ => "float32" }, "_type": "Value"});
        match f.dtype {
            Dtype::Video => continue,
            Dtype::Image => {
                fields.push(Field::new(k, DataType::Struct(image_fields()), true));
                hf.insert(k.clone(), json!({"_type": "Image"}));
            }
            dt => {
                fields.push(Field::new(k, arrow_type(f), true));
                let v = if f.shape == [1] {
                    value(dt)
                } else {
                    json!({"feature": value(dt), "length": f.numel(), "_type": "List"})
                };
                hf.insert(k.clone(), v);
            }
        }
    }
    let meta = json!({"info": {"features": hf}}).to_string();
    Schema::new(fields).with_metadata(std::collections::HashMap::from([(
        "huggingface".to_string(),
        meta,
    )]))
}

fn numeric_array(values: &[f32], f: &Feature) -> ArrayRef {
    let flat: ArrayRef = match f.dtype {
        Dtype::Int64 => Arc::new(Int64Array::from_iter_values(
            values.iter().map(|&v| v as i64),
        )),
        Dtype::Bool => Arc::new(BooleanArray::from(
            values.iter().map(|&v| v != 0.0).collect::<Vec<_>>(),
        )),
        _ => Arc::new(Float32Array::from(values.to_vec())),
    };
    if f.shape == [1] {
        return flat;
    }
    let DataType::FixedSizeList(field, n) = arrow_type(f) else {
        unreachable!("vector feature")
    };
    Arc::new(FixedSizeListArray::new(field, n, flat, None))
}

fn string_list(name: &str, rows: &[Vec<Option<String>>]) -> (Field, ArrayRef) {
    let values = StringArray::from(rows.iter().flatten().cloned().collect::<Vec<_>>());
    let offsets = OffsetBuffer::from_lengths(rows.iter().map(Vec::len));
    let item = Arc::new(Field::new("element", DataType::Utf8, true));
    let arr = ListArray::new(item.clone(), offsets, Arc::new(values), None);
    (Field::new(name, DataType::List(item), true), Arc::new(arr))
}

fn int_list(name: &str, rows: &[Vec<Option<i64>>]) -> (Field, ArrayRef) {
    let values = Int64Array::from(rows.iter().flatten().copied().collect::<Vec<_>>());
    let offsets = OffsetBuffer::from_lengths(rows.iter().map(Vec::len));
    let item = Arc::new(Field::new("element", DataType::Int64, true));
    let arr = ListArray::new(item.clone(), offsets, Arc::new(values), None);
    (Field::new(name, DataType::List(item), true), Arc::new(arr))
}

/// Rows of flat f64 values as nested lists of `shape` ([D] -> list<double>, [3,1,1] ->
/// list<list<list<double>>>), as LeRobot's episode table stores statistics.
fn nested_f64(name: &str, rows: &[Vec<f64>], shape: &[usize]) -> (Field, ArrayRef) {
    let mut arr: ArrayRef = Arc::new(Float64Array::from(
        rows.iter().flatten().copied().collect::<Vec<_>>(),
    ));
    let mut dt = DataType::Float64;
    // Innermost level first: each level groups `shape[d]` items of the level below.
    for d in (1..shape.len()).rev() {
        let count = arr.len() / shape[d].max(1);
        let item = Arc::new(Field::new("element", dt.clone(), true));
        arr = Arc::new(ListArray::new(
            item.clone(),
            OffsetBuffer::from_lengths(std::iter::repeat_n(shape[d], count)),
            arr,
            None,
        ));
        dt = DataType::List(item);
    }
    let item = Arc::new(Field::new("element", dt, true));
    let arr = ListArray::new(
        item.clone(),
        OffsetBuffer::from_lengths(
            rows.iter()
                .map(|r| r.len() / shape[1..].iter().product::<usize>().max(1)),
        ),
        arr,
        None,
    );
    (Field::new(name, DataType::List(item), true), Arc::new(arr))
}

/// meta/tasks.parquet as pandas writes it: task strings as the index (column `task`), with the
/// pandas metadata that makes `pd.read_parquet` restore that index.
fn tasks_batch(tasks: &[String]) -> Result<RecordBatch> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "act-data", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.3.3"
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata(std::collections::HashMap::from([(
        "pandas".to_string(),
        pandas.to_string(),
    )]));
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks.iter())),
        ],
    )
    .map_err(|e| DataError::Invalid(format!("tasks table: {e}")))
}
