//! A small real filesystem for full-disk tests: a tmpfs mounted on a fresh directory, filled
//! until the next write fails with "No space left on device", as a lab machine's disk does
//! while it records video. The workspace's tests write every kind of output onto one (datasets
//! from each importer, exports, checkpoints, eval reports) and check that nothing is lost.
//!
//! Mounting needs the right to mount (root, or a user namespace that grants it); where it is
//! not granted, [`Tmpfs::mount`] says so on stderr and returns `None`, and the test skips.

use std::fs::OpenOptions;
use std::io::{ErrorKind, Write};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A mounted tmpfs, unmounted when dropped.
#[derive(Debug)]
pub struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    /// Mounts a tmpfs of `bytes` (rounded up to whole pages by the kernel) on a fresh
    /// directory, or prints why it cannot and returns `None`.
    pub fn mount(bytes: u64) -> Option<Self> {
        let dir = match tempfile::tempdir() {
            Ok(d) => d,
            Err(e) => {
                eprintln!("skipping the full-disk test: no temp directory ({e})");
                return None;
            }
        };
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir.path())
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Self { dir }),
            Ok(o) => {
                eprintln!(
                    "skipping the full-disk test: mounting a tmpfs is not allowed here ({})",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("skipping the full-disk test: cannot run mount ({e})");
                None
            }
        }
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Writes a filler file until the filesystem is full, then gives back `leave` bytes of it:
    /// the next write larger than that fails with "No space left on device". Returns the
    /// filler's path (remove it to free the space).
    pub fn fill(&self, leave: u64) -> std::io::Result<PathBuf> {
        let path = self.path().join("filler");
        let mut f = OpenOptions::new().create(true).append(true).open(&path)?;
        let block = vec![0xA5u8; 64 * 1024];
        let mut written = f.metadata()?.len();
        loop {
            match f.write(&block) {
                Ok(0) => break,
                Ok(n) => written += n as u64,
                Err(e) if e.kind() == ErrorKind::StorageFull => break,
                Err(e) if e.raw_os_error() == Some(28) => break,
                Err(e) => return Err(e),
            }
        }
        f.set_len(written.saturating_sub(leave))?;
        f.sync_all()?;
        Ok(path)
    }

    /// Every path under the mount but the filler, relative to it, sorted: what a failed write
    /// left behind.
    pub fn contents(&self) -> Vec<PathBuf> {
        walk(self.path())
            .into_iter()
            .filter_map(|p| Some(p.strip_prefix(self.path()).ok()?.to_path_buf()))
            .filter(|rel| rel != Path::new("filler"))
            .collect()
    }
}

/// Every file and directory under `dir`, sorted.
fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p.clone());
            }
            out.push(p);
        }
    }
    out.sort();
    out
}

/// The files (not directories) under `dir`, sorted.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    walk(dir).into_iter().filter(|p| p.is_file()).collect()
}

/// The bytes of `path`: a file's length, or the sum over the files under a directory.
pub fn bytes_under(path: &Path) -> u64 {
    let files = if path.is_dir() {
        files_under(path)
    } else {
        vec![path.to_path_buf()]
    };
    files
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum()
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        // Lazy, so a file a failed test left open does not keep the mount.
        let _ = Command::new("umount")
            .arg("-l")
            .arg(self.dir.path())
            .status();
    }
}

/// Whether an error's text says the disk is full, as the standard library words ENOSPC.
pub fn says_disk_full(message: &str) -> bool {
    message.to_lowercase().contains("no space left")
}
