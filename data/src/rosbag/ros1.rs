//! ROS 1 bag files (format 2.0): records of a header (`name=value` fields, `op` the record kind)
//! and data; messages sit in chunks, uncompressed, LZ4 (frame format) or BZ2; the connections
//! and chunk infos follow the chunks, at the bag header's `index_pos`.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::{Connection, Emit, Le, Serialization, map_file};
use crate::error::{DataError, Result};

pub const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

const OP_MESSAGE: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CHUNK: u8 = 0x05;
const OP_CONNECTION: u8 = 0x07;

pub struct Ros1Bag {
    path: PathBuf,
    map: memmap2::Mmap,
    /// Where the chunks end (the index starts).
    index_pos: usize,
    pub connections: Vec<Connection>,
}

/// One record: its header fields and data, and where it started.
struct Record<'a> {
    at: usize,
    fields: HashMap<&'a str, &'a [u8]>,
    data: &'a [u8],
}

impl<'a> Record<'a> {
    fn op(&self) -> Option<u8> {
        self.fields.get("op").and_then(|v| v.first().copied())
    }
    fn u32(&self, name: &str) -> Option<u32> {
        let v = self.fields.get(name)?;
        Some(u32::from_le_bytes((*v).try_into().ok()?))
    }
    fn u64(&self, name: &str) -> Option<u64> {
        let v = self.fields.get(name)?;
        Some(u64::from_le_bytes((*v).try_into().ok()?))
    }
    fn str(&self, name: &str) -> Option<&'a str> {
        std::str::from_utf8(self.fields.get(name)?).ok()
    }
}

/// `name=value` fields, each prefixed by its length.
fn fields(buf: &[u8]) -> Option<HashMap<&str, &[u8]>> {
    let mut r = Le::new(buf);
    let mut out = HashMap::new();
    while r.remaining() > 0 {
        let n = r.u32()? as usize;
        let field = r.take(n)?;
        let eq = field.iter().position(|&b| b == b'=')?;
        out.insert(std::str::from_utf8(&field[..eq]).ok()?, &field[eq + 1..]);
    }
    Some(out)
}

/// The records of `buf` from `start`, each with its offset plus `base` (the chunk's own place
/// in the file, for errors).
fn records<'a>(
    path: &'a Path,
    buf: &'a [u8],
    start: usize,
    base: &'a str,
) -> impl Iterator<Item = Result<Record<'a>>> + 'a {
    let mut pos = start;
    std::iter::from_fn(move || {
        if pos >= buf.len() {
            return None;
        }
        let at = pos;
        let bad = |what: &str| {
            Some(Err(DataError::record(
                path,
                format!("{base}byte {at}"),
                format!("{what} (the bag is truncated or corrupt)"),
            )))
        };
        let mut r = Le::new(buf);
        r.pos = pos;
        let Some(hlen) = r.u32() else {
            return bad("record header length cut off");
        };
        let Some(header) = r.take(hlen as usize) else {
            return bad(&format!("record header of {hlen} bytes runs past the end"));
        };
        let Some(dlen) = r.u32() else {
            return bad("record data length cut off");
        };
        let Some(data) = r.take(dlen as usize) else {
            return bad(&format!("record data of {dlen} bytes runs past the end"));
        };
        let Some(fields) = fields(header) else {
            return bad("malformed record header fields");
        };
        pos = r.pos;
        Some(Ok(Record { at, fields, data }))
    })
}

impl Ros1Bag {
    pub fn open(path: &Path) -> Result<Self> {
        let map = map_file(path)?;
        let index_pos = {
            let header = match records(path, &map, MAGIC.len(), "").next() {
                Some(r) => r?,
                None => return Err(DataError::record(path, "byte 13", "no bag header record")),
            };
            if header.op() != Some(OP_BAG_HEADER) {
                return Err(DataError::record(
                    path,
                    "byte 13",
                    "the first record is not the bag header",
                ));
            }
            header.u64("index_pos").unwrap_or(0) as usize
        };
        if index_pos == 0 {
            return Err(DataError::record(
                path,
                "byte 13",
                "the bag is not indexed (its recording was interrupted); `rosbag reindex` repairs it",
            ));
        }
        if index_pos > map.len() {
            return Err(DataError::record(
                path,
                format!("byte {index_pos}"),
                format!(
                    "the index starts past the end of the file ({} bytes): the bag is truncated",
                    map.len()
                ),
            ));
        }
        let mut connections: Vec<Connection> = Vec::new();
        for rec in records(path, &map, index_pos, "index, ") {
            let rec = rec?;
            if rec.op() != Some(OP_CONNECTION) {
                continue;
            }
            let c = connection(path, &rec)?;
            if !connections.iter().any(|k| k.id == c.id) {
                connections.push(c);
            }
        }
        Ok(Ros1Bag {
            path: path.to_path_buf(),
            map,
            index_pos,
            connections,
        })
    }

    pub fn for_each(&self, ids: &[u32], emit: &mut Emit<'_>) -> Result<()> {
        let body = &self.map[..self.index_pos];
        let mut first = true;
        for rec in records(&self.path, body, MAGIC.len(), "") {
            let rec = rec?;
            if first {
                first = false; // the bag header
                continue;
            }
            match rec.op() {
                Some(OP_CHUNK) => {
                    let data = self.chunk(&rec)?;
                    let base = format!("chunk at byte {}, ", rec.at);
                    for inner in records(&self.path, &data, 0, &base) {
                        let inner = inner?;
                        if inner.op() == Some(OP_MESSAGE) {
                            self.message(&inner, ids, &base, emit)?;
                        }
                    }
                }
                Some(OP_MESSAGE) => self.message(&rec, ids, "", emit)?,
                _ => {}
            }
        }
        Ok(())
    }

    fn message(
        &self,
        rec: &Record<'_>,
        ids: &[u32],
        base: &str,
        emit: &mut Emit<'_>,
    ) -> Result<()> {
        let (Some(conn), Some(time)) = (rec.u32("conn"), rec.u64("time")) else {
            return Err(DataError::record(
                &self.path,
                format!("{base}byte {}", rec.at),
                "message record without `conn` or `time`",
            ));
        };
        if ids.contains(&conn) {
            emit(conn, ros_time(time), rec.data)?;
        }
        Ok(())
    }

    /// A chunk's records, decompressed.
    fn chunk(&self, rec: &Record<'_>) -> Result<Vec<u8>> {
        let at = format!("chunk at byte {}", rec.at);
        let compression = rec.str("compression").unwrap_or("none");
        let size = rec.u32("size").unwrap_or(0) as usize;
        // The declared size only sizes the first allocation, and only up to 256 MiB.
        let mut out = Vec::with_capacity(size.min(1 << 28));
        let read = match compression {
            "none" => {
                out.extend_from_slice(rec.data);
                Ok(out.len())
            }
            "lz4" => lz4_flex::frame::FrameDecoder::new(rec.data).read_to_end(&mut out),
            "bz2" => bzip2::read::BzDecoder::new(rec.data).read_to_end(&mut out),
            other => {
                return Err(DataError::record(
                    &self.path,
                    at,
                    format!("compression `{other}`: expected none, lz4 or bz2"),
                ));
            }
        };
        read.map_err(|e| {
            DataError::record(
                &self.path,
                &at,
                format!("cannot decompress ({compression}): {e}"),
            )
        })?;
        if out.len() != size {
            return Err(DataError::record(
                &self.path,
                at,
                format!("{} bytes decompressed, the chunk says {size}", out.len()),
            ));
        }
        Ok(out)
    }
}

/// ROS 1 `time`: seconds then nanoseconds, both uint32.
fn ros_time(v: u64) -> i64 {
    let sec = (v & 0xffff_ffff) as i64;
    let nsec = (v >> 32) as i64;
    sec * 1_000_000_000 + nsec
}

fn connection(path: &Path, rec: &Record<'_>) -> Result<Connection> {
    let bad = |what: &str| DataError::record(path, format!("byte {}", rec.at), what.to_string());
    let id = rec
        .u32("conn")
        .ok_or_else(|| bad("connection without `conn`"))?;
    let topic = rec
        .str("topic")
        .ok_or_else(|| bad("connection without `topic`"))?;
    let info = fields(rec.data).ok_or_else(|| bad("malformed connection fields"))?;
    let text = |k: &str| {
        info.get(k)
            .map(|v| String::from_utf8_lossy(v).into_owned())
            .unwrap_or_default()
    };
    let msgtype = text("type");
    if msgtype.is_empty() {
        return Err(bad("connection without `type`"));
    }
    Ok(Connection {
        id,
        topic: topic.to_string(),
        msgtype,
        definition: text("message_definition"),
        serialization: Serialization::Ros1,
    })
}
