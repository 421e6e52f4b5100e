//! Reading a LeRobot dataset (v3.0, and v2.1) into memory: metadata, episodes and the frame table.
//! Camera frames stay on disk and are decoded on request (see [`LeRobotDataset::frames`]) or once
//! into the frame cache.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::Deserialize;

use crate::error::{DataError, Result};
use crate::info::{DatasetInfo, Dtype};
use crate::stats::DatasetStats;
use crate::table::{Columns, read_parquet};
use crate::video;

/// Where one episode's frames of one camera sit inside a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    pub file: PathBuf,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_index: usize,
    pub length: usize,
    pub tasks: Vec<String>,
    /// Global frame range `[from, to)`.
    pub dataset_from_index: usize,
    pub dataset_to_index: usize,
    /// The parquet file that holds this episode's frames.
    pub data_file: PathBuf,
    pub videos: BTreeMap<String, VideoSpan>,
}

/// A numeric feature for all frames, flattened row-major: frame `i` is `values[i*dim..(i+1)*dim]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NumericColumn {
    pub dim: usize,
    pub values: Vec<f32>,
}

impl NumericColumn {
    pub fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }
}

/// An `image` feature's frames stay encoded in their parquet files; this says where each one is.
#[derive(Debug, Clone)]
struct ImageLocation {
    /// (data file, first global index in that file).
    files: Vec<(PathBuf, usize)>,
}

/// (data file, camera key, the encoded images of that file).
type ImageMemo = (PathBuf, String, Vec<Vec<u8>>);

#[derive(Debug)]
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub stats: Option<DatasetStats>,
    /// Task strings by task_index.
    pub tasks: Vec<String>,
    pub episodes: Vec<Episode>,
    pub timestamp: Vec<f32>,
    pub frame_index: Vec<i64>,
    pub episode_index: Vec<i64>,
    pub task_index: Vec<i64>,
    /// Numeric features (state, action, ...) by key.
    pub numeric: BTreeMap<String, NumericColumn>,
    images: BTreeMap<String, ImageLocation>,
    /// The last parquet image column read, so sequential frame access reads each file once.
    image_memo: Mutex<Option<ImageMemo>>,
}

impl LeRobotDataset {
    /// Opens a dataset directory (the one holding `meta/` and `data/`).
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        let info = DatasetInfo::load(&info_path)?;
        let (tasks, episodes) = if info.is_v21() {
            read_meta_v21(&root, &info)?
        } else {
            read_meta_v30(&root, &info)?
        };
        let stats_path = root.join("meta/stats.json");
        let stats = if stats_path.exists() {
            Some(DatasetStats::load(&stats_path)?)
        } else {
            None
        };
        let mut ds = LeRobotDataset {
            root,
            info,
            stats,
            tasks,
            episodes,
            timestamp: Vec::new(),
            frame_index: Vec::new(),
            episode_index: Vec::new(),
            task_index: Vec::new(),
            numeric: BTreeMap::new(),
            images: BTreeMap::new(),
            image_memo: Mutex::new(None),
        };
        ds.read_frames()?;
        ds.check()?;
        Ok(ds)
    }

    pub fn num_frames(&self) -> usize {
        self.timestamp.len()
    }

    pub fn fps(&self) -> f64 {
        self.info.fps
    }

    pub fn camera_keys(&self) -> Vec<String> {
        self.info.camera_keys()
    }

    /// The data files in global order, with the episodes they hold (v3.0 shards several episodes
    /// per file, v2.1 one).
    fn data_files(&self) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = Vec::new();
        for ep in &self.episodes {
            if files.last() != Some(&ep.data_file) {
                files.push(ep.data_file.clone());
            }
        }
        files
    }

    fn read_frames(&mut self) -> Result<()> {
        let numeric_keys = self.info.numeric_keys();
        let image_keys: Vec<String> = self
            .info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == Dtype::Image)
            .map(|(k, _)| k.clone())
            .collect();
        let mut numeric: BTreeMap<String, NumericColumn> = numeric_keys
            .iter()
            .map(|k| {
                let dim = self.info.features[k].numel();
                (
                    k.clone(),
                    NumericColumn {
                        dim,
                        values: Vec::new(),
                    },
                )
            })
            .collect();
        let mut images: BTreeMap<String, ImageLocation> = image_keys
            .iter()
            .map(|k| (k.clone(), ImageLocation { files: Vec::new() }))
            .collect();
        for path in self.data_files() {
            let batch = read_parquet(&path)?;
            let cols = Columns::new(&path, &batch);
            let start = self.timestamp.len();
            let index = cols.scalars_i64("index")?;
            if let Some((row, &i)) = index
                .iter()
                .enumerate()
                .find(|(row, i)| **i != (start + row) as i64)
            {
                return Err(DataError::field(
                    &path,
                    "index",
                    format!(
                        "row {row} has index {i}, expected {} (frames must be stored in index order)",
                        start + row
                    ),
                ));
            }
            self.timestamp
                .extend(cols.scalars_f64("timestamp")?.into_iter().map(|v| v as f32));
            self.frame_index.extend(cols.scalars_i64("frame_index")?);
            self.episode_index
                .extend(cols.scalars_i64("episode_index")?);
            if cols.has("task_index") {
                self.task_index.extend(cols.scalars_i64("task_index")?);
            } else {
                self.task_index.extend(std::iter::repeat_n(0, cols.len()));
            }
            for (key, col) in numeric.iter_mut() {
                let v = cols.vectors_f32(key, col.dim)?;
                if let Some(pos) = v.iter().position(|x| !x.is_finite()) {
                    let row = pos / col.dim;
                    return Err(DataError::field(
                        &path,
                        key.as_str(),
                        format!(
                            "non-finite value {} at row {row} (index {}), dimension {}",
                            v[pos],
                            start + row,
                            pos % col.dim
                        ),
                    ));
                }
                col.values.extend(v);
            }
            for (key, loc) in images.iter_mut() {
                cols.get(key)?;
                loc.files.push((path.clone(), start));
            }
        }
        self.numeric = numeric;
        self.images = images;
        Ok(())
    }

    /// Cross-checks the frame table against the episode metadata.
    fn check(&self) -> Result<()> {
        let n = self.num_frames();
        let episodes_path = self.episodes_path();
        if n != self.info.total_frames {
            return Err(DataError::field(
                self.root.join("meta/info.json"),
                "total_frames",
                format!(
                    "says {}, the data files hold {n} frames",
                    self.info.total_frames
                ),
            ));
        }
        for ep in &self.episodes {
            if ep.dataset_to_index > n || ep.dataset_from_index > ep.dataset_to_index {
                return Err(DataError::field(
                    &episodes_path,
                    "dataset_to_index",
                    format!(
                        "episode {} spans frames {}..{}, but the data holds {n} frames",
                        ep.episode_index, ep.dataset_from_index, ep.dataset_to_index
                    ),
                ));
            }
            let data_file = &ep.data_file;
            for i in ep.dataset_from_index..ep.dataset_to_index {
                if self.episode_index[i] != ep.episode_index as i64 {
                    return Err(DataError::field(
                        data_file,
                        "episode_index",
                        format!(
                            "frame {i} belongs to episode {}, the episode table says {}",
                            self.episode_index[i], ep.episode_index
                        ),
                    ));
                }
                if i > ep.dataset_from_index && self.timestamp[i] <= self.timestamp[i - 1] {
                    return Err(DataError::field(
                        data_file,
                        "timestamp",
                        format!(
                            "not increasing in episode {} at frame_index {}: {} after {}",
                            ep.episode_index,
                            self.frame_index[i],
                            self.timestamp[i],
                            self.timestamp[i - 1]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    fn episodes_path(&self) -> PathBuf {
        if self.info.is_v21() {
            self.root.join("meta/episodes.jsonl")
        } else {
            self.root.join("meta/episodes")
        }
    }

    /// A numeric feature's column, or an error naming info.json and the feature.
    pub fn numeric_feature(&self, key: &str) -> Result<&NumericColumn> {
        self.numeric.get(key).ok_or_else(|| {
            DataError::field(
                self.root.join("meta/info.json"),
                key,
                format!(
                    "no such numeric feature (has {:?})",
                    self.numeric.keys().collect::<Vec<_>>()
                ),
            )
        })
    }

    /// The episode that holds global frame `index`.
    pub fn episode_of(&self, index: usize) -> Result<&Episode> {
        let e = *self.episode_index.get(index).ok_or_else(|| {
            DataError::Invalid(format!(
                "frame {index} is past the dataset end ({} frames)",
                self.num_frames()
            ))
        })?;
        // Opening checked that episodes are numbered by position.
        usize::try_from(e)
            .ok()
            .and_then(|e| self.episodes.get(e))
            .ok_or_else(|| {
                DataError::Invalid(format!(
                    "frame {index} names episode {e}, which the episode table lacks"
                ))
            })
    }

    /// `count` consecutive frames of camera `key` starting at global `index`, as packed RGB24
    /// HxWx3 at `size` (None: the stored size). The frames must lie in one episode.
    pub fn frames(
        &self,
        key: &str,
        index: usize,
        count: usize,
        size: Option<(usize, usize)>,
    ) -> Result<Vec<u8>> {
        let feature = self.info.features.get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "no camera `{key}` in this dataset (has {:?})",
                self.camera_keys()
            ))
        })?;
        let (h, w, _) = feature
            .hwc()
            .ok_or_else(|| DataError::Invalid(format!("`{key}` is not a camera feature")))?;
        let size = size.unwrap_or((h, w));
        match feature.dtype {
            Dtype::Video => {
                let ep = self.episode_of(index)?;
                if index + count > ep.dataset_to_index {
                    return Err(DataError::Invalid(format!(
                        "frames {index}..{} cross the end of episode {}",
                        index + count,
                        ep.episode_index
                    )));
                }
                let span = ep.videos.get(key).ok_or_else(|| {
                    DataError::field(
                        self.episodes_path(),
                        format!("videos/{key}"),
                        format!("missing for episode {}", ep.episode_index),
                    )
                })?;
                let t = span.from_timestamp + self.timestamp[index] as f64;
                video::decode_frames(&span.file, t, count, self.info.fps, size, (h, w))
            }
            Dtype::Image => {
                let mut out = Vec::with_capacity(count * size.0 * size.1 * 3);
                let (file, encoded) = self.parquet_images(key, index, count)?;
                for e in encoded {
                    let (fh, fw, rgb) = video::decode_image(&e, &file)?;
                    if (fh, fw) != (h, w) {
                        return Err(DataError::field(
                            &file,
                            key,
                            format!("image is {fw}x{fh}, info.json says {w}x{h}"),
                        ));
                    }
                    out.extend(video::resize_rgb(rgb, (fh, fw), size));
                }
                Ok(out)
            }
            _ => Err(DataError::Invalid(format!(
                "`{key}` is not a camera feature"
            ))),
        }
    }

    /// The encoded images of frames `index..index+count` (one data file), read from the parquet
    /// file once and kept while calls stay in that file.
    fn parquet_images(
        &self,
        key: &str,
        index: usize,
        count: usize,
    ) -> Result<(PathBuf, Vec<Vec<u8>>)> {
        let loc = &self.images[key];
        let pos = loc.files.partition_point(|(_, start)| *start <= index);
        let (file, start) = &loc.files[pos.saturating_sub(1)];
        let mut memo = self.image_memo.lock().unwrap_or_else(|p| p.into_inner());
        if !matches!(&*memo, Some((f, k, _)) if f == file && k == key) {
            let batch = read_parquet(file)?;
            let bytes = Columns::new(file, &batch).image_bytes(key)?;
            *memo = Some((file.clone(), key.to_string(), bytes));
        }
        let bytes = memo
            .as_ref()
            .map(|(_, _, b)| b)
            .ok_or_else(|| DataError::Invalid("image memo empty".into()))?;
        let slice = bytes
            .get(index - start..index - start + count)
            .ok_or_else(|| {
                DataError::field(
                    file,
                    key,
                    format!("no images for frames {index}..{}", index + count),
                )
            })?;
        Ok((file.clone(), slice.to_vec()))
    }
}

// ---- v3.0 metadata ---------------------------------------------------------------------------

fn read_tasks_v30(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    let batch = read_parquet(&path)?;
    let cols = Columns::new(&path, &batch);
    let idx = cols.scalars_i64("task_index")?;
    // pandas stores the task strings as the frame's index: a column named `task` or
    // `__index_level_0__`.
    let name = ["task", "__index_level_0__"]
        .into_iter()
        .find(|n| cols.has(n))
        .ok_or_else(|| DataError::field(&path, "task", "column missing"))?;
    let names = cols.strings(name)?;
    let mut tasks = vec![String::new(); idx.len()];
    for (i, t) in idx.iter().zip(names) {
        let slot = tasks.get_mut(*i as usize).ok_or_else(|| {
            DataError::field(
                &path,
                "task_index",
                format!("{i} is out of range 0..{}", idx.len()),
            )
        })?;
        *slot = t;
    }
    Ok(tasks)
}

fn read_meta_v30(root: &Path, info: &DatasetInfo) -> Result<(Vec<String>, Vec<Episode>)> {
    let tasks = read_tasks_v30(root)?;
    let mut files = Vec::new();
    let dir = root.join("meta/episodes");
    let chunks = std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
    for chunk in chunks {
        let chunk = chunk.map_err(|e| DataError::io(&dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| DataError::io(&chunk, e))? {
            let f = f.map_err(|e| DataError::io(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                files.push(f);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::field(
            &dir,
            "episodes",
            "no episode parquet files",
        ));
    }
    let video_keys = info.video_keys();
    let mut episodes = Vec::new();
    for path in &files {
        let batch = read_parquet(path)?;
        let c = Columns::new(path, &batch);
        let index = c.scalars_i64("episode_index")?;
        let length = c.scalars_i64("length")?;
        let from = c.scalars_i64("dataset_from_index")?;
        let to = c.scalars_i64("dataset_to_index")?;
        let chunk = c.scalars_i64("data/chunk_index")?;
        let file = c.scalars_i64("data/file_index")?;
        let ep_tasks = c.string_lists("tasks")?;
        let mut vids = Vec::new();
        for key in &video_keys {
            vids.push((
                key.clone(),
                c.scalars_i64(&format!("videos/{key}/chunk_index"))?,
                c.scalars_i64(&format!("videos/{key}/file_index"))?,
                c.scalars_f64(&format!("videos/{key}/from_timestamp"))?,
                c.scalars_f64(&format!("videos/{key}/to_timestamp"))?,
            ));
        }
        for r in 0..c.len() {
            let mut videos = BTreeMap::new();
            for (key, vc, vf, vfrom, vto) in &vids {
                let rel = info
                    .video_file(key, vc[r] as usize, vf[r] as usize)
                    .unwrap_or_default();
                videos.insert(
                    key.clone(),
                    VideoSpan {
                        file: root.join(rel),
                        from_timestamp: vfrom[r],
                        to_timestamp: vto[r],
                    },
                );
            }
            let non_neg = |v: i64, field: &str| -> Result<usize> {
                usize::try_from(v).map_err(|_| {
                    DataError::field(path, field, format!("{v} is negative (row {r})"))
                })
            };
            let ep = Episode {
                episode_index: non_neg(index[r], "episode_index")?,
                length: non_neg(length[r], "length")?,
                tasks: ep_tasks[r].clone(),
                dataset_from_index: non_neg(from[r], "dataset_from_index")?,
                dataset_to_index: non_neg(to[r], "dataset_to_index")?,
                data_file: root.join(info.data_file(
                    non_neg(chunk[r], "data/chunk_index")?,
                    non_neg(file[r], "data/file_index")?,
                )),
                videos,
            };
            if ep.dataset_to_index - ep.dataset_from_index.min(ep.dataset_to_index) != ep.length {
                return Err(DataError::field(
                    path,
                    "length",
                    format!(
                        "episode {} has length {} but spans {}..{}",
                        ep.episode_index, ep.length, ep.dataset_from_index, ep.dataset_to_index
                    ),
                ));
            }
            episodes.push(ep);
        }
    }
    episodes.sort_by_key(|e| e.episode_index);
    for (i, ep) in episodes.iter().enumerate() {
        if ep.episode_index != i {
            return Err(DataError::field(
                &dir,
                "episode_index",
                format!(
                    "episodes must be numbered 0..{}, found {} at position {i}",
                    episodes.len(),
                    ep.episode_index
                ),
            ));
        }
    }
    if episodes.len() != info.total_episodes {
        return Err(DataError::field(
            root.join("meta/info.json"),
            "total_episodes",
            format!(
                "says {}, meta/episodes holds {}",
                info.total_episodes,
                episodes.len()
            ),
        ));
    }
    Ok((tasks, episodes))
}

// ---- v2.1 metadata ---------------------------------------------------------------------------

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l)
                .map_err(|e| DataError::field(path, format!("line {}", n + 1), e.to_string()))
        })
        .collect()
}

#[derive(Deserialize)]
struct EpisodeLineV21 {
    episode_index: usize,
    #[serde(default)]
    tasks: Vec<String>,
    length: usize,
}

#[derive(Deserialize)]
struct TaskLineV21 {
    task_index: usize,
    task: String,
}

fn read_meta_v21(root: &Path, info: &DatasetInfo) -> Result<(Vec<String>, Vec<Episode>)> {
    let tasks_path = root.join("meta/tasks.jsonl");
    let mut lines: Vec<TaskLineV21> = read_jsonl(&tasks_path)?;
    lines.sort_by_key(|t| t.task_index);
    let tasks = lines.into_iter().map(|t| t.task).collect();
    let ep_path = root.join("meta/episodes.jsonl");
    let mut lines: Vec<EpisodeLineV21> = read_jsonl(&ep_path)?;
    lines.sort_by_key(|e| e.episode_index);
    let mut episodes = Vec::with_capacity(lines.len());
    let mut from = 0;
    for (i, l) in lines.into_iter().enumerate() {
        if l.episode_index != i {
            return Err(DataError::field(
                &ep_path,
                "episode_index",
                format!(
                    "episodes must be numbered 0..N, found {} at position {i}",
                    l.episode_index
                ),
            ));
        }
        let chunk = l.episode_index / info.chunks_size.max(1);
        let videos = info
            .video_keys()
            .into_iter()
            .map(|key| {
                let rel = info
                    .video_file(&key, chunk, l.episode_index)
                    .unwrap_or_default();
                let span = VideoSpan {
                    file: root.join(rel),
                    from_timestamp: 0.0,
                    to_timestamp: l.length as f64 / info.fps,
                };
                (key, span)
            })
            .collect();
        episodes.push(Episode {
            episode_index: l.episode_index,
            length: l.length,
            tasks: l.tasks,
            dataset_from_index: from,
            dataset_to_index: from + l.length,
            data_file: root.join(info.data_file(chunk, l.episode_index)),
            videos,
        });
        from += l.length;
    }
    if episodes.len() != info.total_episodes {
        return Err(DataError::field(
            root.join("meta/info.json"),
            "total_episodes",
            format!(
                "says {}, meta/episodes.jsonl holds {}",
                info.total_episodes,
                episodes.len()
            ),
        ));
    }
    Ok((tasks, episodes))
}
