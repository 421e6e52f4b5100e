//! rosbag2 directories: `metadata.yaml` names the storage (sqlite3 or MCAP), the files it is
//! split into, and the compression (none, each message zstd, or each file zstd).

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::mcap::McapFile;
use super::{Connection, Emit, Serialization, Storage};
use crate::error::{DataError, Result};

#[derive(Deserialize)]
struct Metadata {
    rosbag2_bagfile_information: Information,
}

#[derive(Deserialize)]
struct Information {
    storage_identifier: String,
    relative_file_paths: Vec<String>,
    #[serde(default)]
    compression_format: Option<String>,
    #[serde(default)]
    compression_mode: Option<String>,
}

enum File {
    Sqlite(rusqlite::Connection),
    Mcap(McapFile),
}

/// One file of the bag, with its path (for errors) and its own connection ids -> ours.
struct SplitFile {
    path: PathBuf,
    file: File,
    ids: Vec<(u32, u32)>,
}

pub struct Rosbag2 {
    storage: Storage,
    files: Vec<SplitFile>,
    /// Each message compressed with zstd (`compression_mode: message`).
    message_zstd: bool,
    pub connections: Vec<Connection>,
    /// Where files stored whole-file compressed are decompressed to, for as long as the bag is open.
    _scratch: Option<tempfile::TempDir>,
}

impl Rosbag2 {
    pub fn open(dir: &Path) -> Result<Self> {
        let meta_path = dir.join("metadata.yaml");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| DataError::io(&meta_path, e))?;
        let meta: Metadata = serde_yaml_ng::from_str(&text).map_err(|e| {
            DataError::field(
                &meta_path,
                "rosbag2_bagfile_information",
                format!("not a rosbag2 metadata file: {e}"),
            )
        })?;
        let info = meta.rosbag2_bagfile_information;
        let storage = match info.storage_identifier.as_str() {
            "sqlite3" => Storage::Sqlite3,
            "mcap" => Storage::Mcap,
            other => {
                return Err(DataError::field(
                    &meta_path,
                    "storage_identifier",
                    format!("`{other}`: expected sqlite3 or mcap"),
                ));
            }
        };
        let mode = info.compression_mode.unwrap_or_default().to_lowercase();
        let format = info.compression_format.unwrap_or_default().to_lowercase();
        if !matches!(mode.as_str(), "" | "none") && format != "zstd" {
            return Err(DataError::field(
                &meta_path,
                "compression_format",
                format!("`{format}`: only zstd is supported"),
            ));
        }
        let file_zstd = mode == "file";
        let message_zstd = mode == "message";
        if !matches!(mode.as_str(), "" | "none" | "file" | "message") {
            return Err(DataError::field(
                &meta_path,
                "compression_mode",
                format!("`{mode}`: expected none, file or message"),
            ));
        }
        if info.relative_file_paths.is_empty() {
            return Err(DataError::field(
                &meta_path,
                "relative_file_paths",
                "empty: the bag has no storage files",
            ));
        }
        let scratch = if file_zstd {
            Some(tempfile::tempdir().map_err(|e| DataError::io(std::env::temp_dir(), e))?)
        } else {
            None
        };
        let mut connections: Vec<Connection> = Vec::new();
        let mut files = Vec::new();
        for rel in &info.relative_file_paths {
            let stored = dir.join(rel);
            let path = match &scratch {
                Some(s) => unzstd_file(&stored, s.path())?,
                None => stored.clone(),
            };
            let (file, own) = match storage {
                Storage::Sqlite3 => {
                    let db = open_sqlite(&path, &stored)?;
                    let own = sqlite_topics(&db, &stored)?;
                    (File::Sqlite(db), own)
                }
                _ => {
                    let m = McapFile::open(&path)?;
                    let own = m.connections.clone();
                    (File::Mcap(m), own)
                }
            };
            // Topics are matched across split files by name and type.
            let mut ids = Vec::new();
            for c in own {
                let global = match connections
                    .iter()
                    .find(|k| k.topic == c.topic && k.msgtype == c.msgtype)
                {
                    Some(k) => k.id,
                    None => {
                        let id = connections.len() as u32;
                        connections.push(Connection { id, ..c.clone() });
                        id
                    }
                };
                ids.push((c.id, global));
            }
            files.push(SplitFile {
                path: stored,
                file,
                ids,
            });
        }
        Ok(Rosbag2 {
            storage,
            files,
            message_zstd,
            connections,
            _scratch: scratch,
        })
    }

    pub fn storage(&self) -> Storage {
        self.storage
    }

    pub fn for_each(&self, ids: &[u32], emit: &mut Emit<'_>) -> Result<()> {
        let mut buf = Vec::new();
        for SplitFile {
            path,
            file,
            ids: map,
        } in &self.files
        {
            let own: Vec<u32> = map
                .iter()
                .filter(|(_, g)| ids.contains(g))
                .map(|(o, _)| *o)
                .collect();
            let global = |o: u32| map.iter().find(|(k, _)| *k == o).map(|(_, g)| *g);
            let zstd = self.message_zstd;
            let mut forward = |o: u32, t: i64, data: &[u8], at: &dyn Fn() -> String| {
                let Some(g) = global(o) else { return Ok(()) };
                if !zstd {
                    return emit(g, t, data);
                }
                buf.clear();
                zstd::stream::read::Decoder::new(data)
                    .and_then(|mut d| d.read_to_end(&mut buf))
                    .map_err(|e| {
                        DataError::record(path, at(), format!("cannot decompress (zstd): {e}"))
                    })?;
                emit(g, t, &buf)
            };
            match file {
                File::Mcap(m) => m.for_each(&own, &mut |o, t, d| {
                    forward(o, t, d, &|| "a message".to_string())
                })?,
                File::Sqlite(db) => {
                    let list: Vec<String> = own.iter().map(u32::to_string).collect();
                    let sql = format!(
                        "SELECT id, topic_id, timestamp, data FROM messages WHERE topic_id IN ({}) ORDER BY timestamp, id",
                        list.join(",")
                    );
                    let err = |e: rusqlite::Error| {
                        DataError::record(path, "table messages", e.to_string())
                    };
                    let mut stmt = db.prepare(&sql).map_err(err)?;
                    let mut rows = stmt.query([]).map_err(err)?;
                    while let Some(row) = rows.next().map_err(err)? {
                        let id: i64 = row.get(0).map_err(err)?;
                        let topic: i64 = row.get(1).map_err(err)?;
                        let t: i64 = row.get(2).map_err(err)?;
                        let data = row.get_ref(3).map_err(err)?;
                        let data = data.as_blob().map_err(|e| {
                            DataError::record(path, format!("message id {id}"), e.to_string())
                        })?;
                        forward(topic as u32, t, data, &|| format!("message id {id}"))?;
                    }
                }
            }
        }
        Ok(())
    }
}

fn open_sqlite(path: &Path, stored: &Path) -> Result<rusqlite::Connection> {
    if !path.is_file() {
        return Err(DataError::io(
            stored,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "listed in metadata.yaml's relative_file_paths but missing",
            ),
        ));
    }
    rusqlite::Connection::open_with_flags(
        path,
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| DataError::record(stored, "database", e.to_string()))
}

/// The `topics` table, with the message definitions where the bag has them (rosbag2 8+).
fn sqlite_topics(db: &rusqlite::Connection, path: &Path) -> Result<Vec<Connection>> {
    let err = |e: rusqlite::Error| {
        DataError::record(path, "table topics", format!("not a rosbag2 database: {e}"))
    };
    let mut stmt = db
        .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
        .map_err(err)?;
    let rows = stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
                r.get::<_, String>(3)?,
            ))
        })
        .map_err(err)?;
    let mut out = Vec::new();
    for row in rows {
        let (id, topic, msgtype, format) = row.map_err(err)?;
        out.push(Connection {
            id: id as u32,
            topic,
            definition: definition(db, &msgtype).unwrap_or_default(),
            msgtype,
            serialization: match format.as_str() {
                "cdr" => Serialization::Cdr,
                _ => Serialization::Other,
            },
        });
    }
    Ok(out)
}

fn definition(db: &rusqlite::Connection, msgtype: &str) -> Option<String> {
    db.query_row(
        "SELECT encoded_message_definition FROM message_definitions WHERE topic_type = ?1",
        [msgtype],
        |r| r.get(0),
    )
    .ok()
}

/// A storage file compressed whole (`compression_mode: file`), decompressed into `scratch`.
fn unzstd_file(stored: &Path, scratch: &Path) -> Result<PathBuf> {
    let name = stored
        .file_name()
        .map(|n| n.to_string_lossy().trim_end_matches(".zstd").to_string())
        .unwrap_or_else(|| "storage".into());
    let out = scratch.join(name);
    let src = std::fs::File::open(stored).map_err(|e| DataError::io(stored, e))?;
    let mut dst = std::fs::File::create(&out).map_err(|e| DataError::io(&out, e))?;
    zstd::stream::copy_decode(src, &mut dst)
        .map_err(|e| DataError::record(stored, "file", format!("cannot decompress (zstd): {e}")))?;
    Ok(out)
}
