//! MCAP files (the rosbag2 default since Iron, and Foxglove's format): a magic, then records of
//! an opcode, a uint64 length and a body. Schemas and channels precede the messages that use
//! them; messages usually sit in chunks (uncompressed, zstd or LZ4 frames). The summary section
//! at the end repeats every schema and channel, so the topics are known without a full scan.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::{Connection, Emit, Le, Serialization, map_file};
use crate::error::{DataError, Result};

pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0f;

pub struct McapFile {
    path: PathBuf,
    map: memmap2::Mmap,
    pub connections: Vec<Connection>,
}

/// A schema as a channel refers to it: its name and definition.
type Schemas = HashMap<u16, (String, String)>;

fn string<'a>(r: &mut Le<'a>) -> Option<&'a str> {
    let n = r.u32()? as usize;
    std::str::from_utf8(r.take(n)?).ok()
}

/// Records of `buf` from `start` as `(offset, opcode, body)`, stopping at the data end or
/// footer; `base` says where `buf` sits (for errors inside a chunk).
fn records<'a>(
    path: &'a Path,
    buf: &'a [u8],
    start: usize,
    base: &'a str,
) -> impl Iterator<Item = Result<(usize, u8, &'a [u8])>> + 'a {
    let mut pos = start;
    let mut done = false;
    std::iter::from_fn(move || {
        if done || pos >= buf.len() {
            return None;
        }
        let mut r = Le::new(buf);
        r.pos = pos;
        let at = pos;
        let (Some(op), Some(len)) = (r.u8(), r.u64()) else {
            done = true;
            return Some(Err(DataError::record(
                path,
                format!("{base}byte {at}"),
                "record header cut off (the file is truncated)",
            )));
        };
        let Some(body) = usize::try_from(len).ok().and_then(|n| r.take(n)) else {
            done = true;
            return Some(Err(DataError::record(
                path,
                format!("{base}byte {at}"),
                format!(
                    "record (opcode {op:#04x}) of {len} bytes runs past the end (the file is truncated or corrupt)"
                ),
            )));
        };
        pos = r.pos;
        if op == OP_DATA_END || op == OP_FOOTER {
            done = true;
        }
        Some(Ok((at, op, body)))
    })
}

impl McapFile {
    pub fn open(path: &Path) -> Result<Self> {
        let map = map_file(path)?;
        let mut schemas = Schemas::new();
        let mut channels = Vec::new();
        match summary_start(&map) {
            Some(start) => scan(path, &map, start, "", &mut schemas, &mut channels, false)?,
            // No summary (or a file cut short): every record, chunks opened.
            None => scan(
                path,
                &map,
                MAGIC.len(),
                "",
                &mut schemas,
                &mut channels,
                true,
            )?,
        }
        let mut connections: Vec<Connection> = Vec::new();
        for (at, body) in &channels {
            let c = channel(path, at, body, &schemas)?;
            if !connections.iter().any(|k| k.id == c.id) {
                connections.push(c);
            }
        }
        Ok(McapFile {
            path: path.to_path_buf(),
            map,
            connections,
        })
    }

    pub fn for_each(&self, ids: &[u32], emit: &mut Emit<'_>) -> Result<()> {
        let path = &self.path;
        let mut message = |at: String, body: &[u8]| -> Result<()> {
            let mut r = Le::new(body);
            let (Some(channel), Some(_seq), Some(log_time), Some(_publish)) =
                (r.u16(), r.u32(), r.u64(), r.u64())
            else {
                return Err(DataError::record(path, at, "message record cut off"));
            };
            if ids.contains(&u32::from(channel)) {
                emit(u32::from(channel), log_time as i64, &body[r.pos..])?;
            }
            Ok(())
        };
        for rec in records(path, &self.map, MAGIC.len(), "") {
            let (at, op, body) = rec?;
            match op {
                OP_MESSAGE => message(format!("byte {at}"), body)?,
                OP_CHUNK => {
                    let data = chunk(path, at, body)?;
                    let base = format!("chunk at byte {at}, ");
                    for inner in records(path, &data, 0, &base) {
                        let (iat, iop, ibody) = inner?;
                        if iop == OP_MESSAGE {
                            message(format!("{base}byte {iat}"), ibody)?;
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// Collects the schema and channel records of `buf` from `start`, looking into chunks when
/// `chunks` is set.
fn scan(
    path: &Path,
    buf: &[u8],
    start: usize,
    base: &str,
    schemas: &mut Schemas,
    channels: &mut Vec<(String, Vec<u8>)>,
    chunks: bool,
) -> Result<()> {
    for rec in records(path, buf, start, base) {
        let (at, op, body) = rec?;
        let here = format!("{base}byte {at}");
        match op {
            OP_SCHEMA => schema(path, &here, body, schemas)?,
            OP_CHANNEL => channels.push((here, body.to_vec())),
            OP_CHUNK if chunks => {
                let data = chunk(path, at, body)?;
                let inner = format!("chunk at byte {at}, ");
                scan(path, &data, 0, &inner, schemas, channels, false)?;
            }
            _ => {}
        }
    }
    Ok(())
}

/// Where the summary section starts, from the footer, when the file is complete and has one.
fn summary_start(map: &[u8]) -> Option<usize> {
    let n = map.len();
    // Footer record: opcode, length 20, summary_start, summary_offset_start, crc; then the magic.
    if n < MAGIC.len() * 2 + 29 || &map[n - MAGIC.len()..] != MAGIC {
        return None;
    }
    let mut r = Le::new(&map[n - MAGIC.len() - 29..n - MAGIC.len()]);
    if r.u8()? != OP_FOOTER || r.u64()? != 20 {
        return None;
    }
    let start = r.u64()? as usize;
    (start >= MAGIC.len() && start < n).then_some(start)
}

fn schema(path: &Path, at: &str, body: &[u8], out: &mut Schemas) -> Result<()> {
    let mut r = Le::new(body);
    let parsed = (|| {
        let id = r.u16()?;
        let name = string(&mut r)?.to_string();
        let _encoding = string(&mut r)?;
        let n = r.u32()? as usize;
        let data = String::from_utf8_lossy(r.take(n)?).into_owned();
        Some((id, name, data))
    })();
    let (id, name, data) =
        parsed.ok_or_else(|| DataError::record(path, at, "schema record cut off"))?;
    out.insert(id, (name, data));
    Ok(())
}

fn channel(path: &Path, at: &str, body: &[u8], schemas: &Schemas) -> Result<Connection> {
    let mut r = Le::new(body);
    let parsed = (|| {
        let id = r.u16()?;
        let schema_id = r.u16()?;
        let topic = string(&mut r)?.to_string();
        let encoding = string(&mut r)?.to_string();
        Some((id, schema_id, topic, encoding))
    })();
    let (id, schema_id, topic, encoding) =
        parsed.ok_or_else(|| DataError::record(path, at, "channel record cut off"))?;
    let (msgtype, definition) = schemas.get(&schema_id).cloned().unwrap_or_default();
    let serialization = match encoding.as_str() {
        "cdr" => Serialization::Cdr,
        "ros1" => Serialization::Ros1,
        _ => Serialization::Other,
    };
    Ok(Connection {
        id: u32::from(id),
        topic,
        msgtype: if msgtype.is_empty() {
            format!("({encoding})")
        } else {
            msgtype
        },
        definition,
        serialization,
    })
}

/// A chunk's records, decompressed.
fn chunk(path: &Path, at: usize, body: &[u8]) -> Result<Vec<u8>> {
    let where_ = format!("chunk at byte {at}");
    let mut r = Le::new(body);
    let parsed = (|| {
        let _start = r.u64()?;
        let _end = r.u64()?;
        let size = r.u64()?;
        let _crc = r.u32()?;
        let compression = string(&mut r)?.to_string();
        let n = usize::try_from(r.u64()?).ok()?;
        Some((size, compression, r.take(n)?))
    })();
    let (size, compression, records) =
        parsed.ok_or_else(|| DataError::record(path, &where_, "chunk record cut off"))?;
    // The declared size only sizes the first allocation, and only up to 256 MiB.
    let mut out = Vec::with_capacity((size as usize).min(1 << 28));
    let read = match compression.as_str() {
        "" => {
            out.extend_from_slice(records);
            Ok(out.len())
        }
        "zstd" => {
            zstd::stream::read::Decoder::new(records).and_then(|mut d| d.read_to_end(&mut out))
        }
        "lz4" => lz4_flex::frame::FrameDecoder::new(records).read_to_end(&mut out),
        other => {
            return Err(DataError::record(
                path,
                where_,
                format!("compression `{other}`: expected none, zstd or lz4"),
            ));
        }
    };
    read.map_err(|e| {
        DataError::record(
            path,
            &where_,
            format!("cannot decompress ({compression}): {e}"),
        )
    })?;
    if out.len() as u64 != size {
        return Err(DataError::record(
            path,
            where_,
            format!("{} bytes decompressed, the chunk says {size}", out.len()),
        ));
    }
    Ok(out)
}
