//! The frame cache: every camera frame decoded once, at the training resolution, into a
//! file-backed uint8 store (`[frames, H, W, 3]`, memory-mapped), so training never decodes video in
//! its hot loop. A manifest beside each store holds a fingerprint of the sources (info.json, and
//! the size and mtime of every video or data file); a changed source rebuilds the store.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use memmap2::Mmap;
use serde::{Deserialize, Serialize};

use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result, write_atomic};
use crate::info::Dtype;
use crate::sample::FrameSource;

const FORMAT: u32 = 1;

#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct Manifest {
    format: u32,
    fingerprint: String,
    frames: usize,
    height: usize,
    width: usize,
}

struct Store {
    size: (usize, usize),
    map: Mmap,
}

pub struct FrameCache {
    stores: BTreeMap<String, Store>,
}

/// The default cache root: `$ACT_CACHE_DIR`, else `$XDG_CACHE_HOME/act-rs/frames`, else
/// `~/.cache/act-rs/frames`.
pub fn default_root() -> PathBuf {
    if let Some(d) = std::env::var_os("ACT_CACHE_DIR") {
        return PathBuf::from(d);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("act-rs/frames")
}

/// FNV-1a, stable across Rust versions (std's hasher is not).
fn fnv(bytes: &[u8], mut h: u64) -> u64 {
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}
const FNV0: u64 = 0xcbf29ce484222325;

fn file_sig(path: &Path, h: u64) -> Result<u64> {
    let m = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
    let mtime = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    let h = fnv(path.to_string_lossy().as_bytes(), h);
    let h = fnv(&m.len().to_le_bytes(), h);
    Ok(fnv(&mtime.to_le_bytes(), h))
}

fn fingerprint(ds: &LeRobotDataset, key: &str, size: (usize, usize)) -> Result<String> {
    let info = ds.root.join("meta/info.json");
    let text = std::fs::read(&info).map_err(|e| DataError::io(&info, e))?;
    let mut h = fnv(&text, FNV0);
    h = fnv(
        format!("{key}:{}x{}:{FORMAT}", size.0, size.1).as_bytes(),
        h,
    );
    let mut files: Vec<&Path> = Vec::new();
    for ep in &ds.episodes {
        match ep.videos.get(key) {
            Some(span) => files.push(&span.file),
            None => files.push(&ep.data_file),
        }
    }
    files.dedup();
    for f in files {
        h = file_sig(f, h)?;
    }
    Ok(format!("{h:016x}"))
}

/// Where `ds`'s caches live under `root`: one folder per dataset (its name plus a hash of its
/// absolute path).
pub fn dataset_dir(root: &Path, ds: &LeRobotDataset) -> PathBuf {
    let abs = std::fs::canonicalize(&ds.root).unwrap_or_else(|_| ds.root.clone());
    let name = abs
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    root.join(format!(
        "{name}-{:08x}",
        fnv(abs.to_string_lossy().as_bytes(), FNV0) as u32
    ))
}

impl FrameCache {
    /// Opens the caches of `keys` at `size` (None: each camera's stored size), building any that
    /// is missing or stale. Shows a progress bar while decoding.
    pub fn open_or_build(
        ds: &LeRobotDataset,
        root: &Path,
        keys: &[String],
        size: Option<(usize, usize)>,
    ) -> Result<Self> {
        let dir = dataset_dir(root, ds);
        let mut stores = BTreeMap::new();
        for key in keys {
            let f = ds
                .info
                .features
                .get(key)
                .filter(|f| f.dtype.is_visual())
                .ok_or_else(|| {
                    DataError::Invalid(format!(
                        "no camera `{key}` in {} (cameras: {:?})",
                        ds.root.display(),
                        ds.camera_keys()
                    ))
                })?;
            let (h, w, _) = f.hwc().unwrap_or((0, 0, 0));
            let size = size.unwrap_or((h, w));
            let stem = format!("{}.{}x{}", key, size.0, size.1);
            let data = dir.join(format!("{stem}.u8"));
            let manifest_path = dir.join(format!("{stem}.json"));
            let want = Manifest {
                format: FORMAT,
                fingerprint: fingerprint(ds, key, size)?,
                frames: ds.num_frames(),
                height: size.0,
                width: size.1,
            };
            let have: Option<Manifest> = std::fs::read(&manifest_path)
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            let len_ok = std::fs::metadata(&data)
                .map(|m| m.len() as usize == want.frames * size.0 * size.1 * 3)
                .unwrap_or(false);
            if have.as_ref() != Some(&want) || !len_ok {
                tracing::info!(camera = %key, "building frame cache at {}", data.display());
                build(ds, key, size, &data)?;
                let text = serde_json::to_vec_pretty(&want)
                    .map_err(|e| DataError::Invalid(e.to_string()))?;
                write_atomic(&manifest_path, &text)?;
            }
            let file = File::open(&data).map_err(|e| DataError::io(&data, e))?;
            // SAFETY: the store is written once, then only read; a rebuild writes a new file and
            // renames it over this path, which leaves existing maps of the old inode intact.
            let map = unsafe { Mmap::map(&file) }.map_err(|e| DataError::io(&data, e))?;
            stores.insert(key.clone(), Store { size, map });
        }
        Ok(Self { stores })
    }

    fn store(&self, key: &str) -> Result<&Store> {
        self.stores
            .get(key)
            .ok_or_else(|| DataError::Invalid(format!("camera `{key}` is not in the frame cache")))
    }
}

impl FrameSource for FrameCache {
    fn frame_size(&self, key: &str) -> Result<(usize, usize)> {
        Ok(self.store(key)?.size)
    }

    fn provides(&self, key: &str) -> bool {
        self.stores.contains_key(key)
    }

    fn frame(&self, key: &str, index: usize) -> Result<Cow<'_, [u8]>> {
        let s = self.store(key)?;
        let n = s.size.0 * s.size.1 * 3;
        s.map
            .get(index * n..(index + 1) * n)
            .map(Cow::Borrowed)
            .ok_or_else(|| {
                DataError::Invalid(format!("frame {index} is past the cache of `{key}`"))
            })
    }
}

/// Decodes every frame of camera `key`, episode by episode on worker threads, into a temporary
/// file that is renamed to `path` when complete.
fn build(ds: &LeRobotDataset, key: &str, size: (usize, usize), path: &Path) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| DataError::io(dir, e))?;
    let frame = size.0 * size.1 * 3;
    tmp.as_file()
        .set_len((ds.num_frames() * frame) as u64)
        .map_err(|e| DataError::io(path, e))?;
    let bar = crate::progress::bar(ds.num_frames() as u64, "frames", format!("decoding {key}"));
    let next = std::sync::atomic::AtomicUsize::new(0);
    // Video decoding runs in ffmpeg (itself threaded); two episodes in flight keep both busy.
    let workers = if ds.info.features[key].dtype == Dtype::Video {
        2
    } else {
        std::thread::available_parallelism().map_or(2, |n| n.get())
    };
    let file = tmp.as_file();
    let result: Result<()> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                s.spawn(|| -> Result<()> {
                    loop {
                        let e = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(ep) = ds.episodes.get(e) else {
                            return Ok(());
                        };
                        let bytes = ds.frames(key, ep.dataset_from_index, ep.length, Some(size))?;
                        file.write_all_at(&bytes, (ep.dataset_from_index * frame) as u64)
                            .map_err(|err| DataError::io(path, err))?;
                        bar.inc(ep.length as u64);
                    }
                })
            })
            .collect();
        handles.into_iter().try_for_each(|h| {
            h.join()
                .unwrap_or_else(|_| Err(DataError::Invalid("cache worker panicked".into())))
        })
    });
    bar.finish_and_clear();
    result?;
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}
