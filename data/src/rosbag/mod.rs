//! ROS bags without a ROS install: ROS 1 `.bag` files, rosbag2 directories (sqlite3 or MCAP
//! storage) and single `.mcap` files, read into the topics a LeRobot dataset maps.
//!
//! Reading is kept apart from timing: [`Bag`] yields each connection's raw messages with the
//! time the recorder logged them, [`msg`] decodes the message types a robot dataset needs, and
//! [`crate::clock`] puts the topics on the dataset's uniform clock ([`import`]).

mod import;
mod mcap;
pub mod msg;
mod ros1;
mod rosbag2;

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{DataError, Result};

pub use import::{
    DroppedFrames, Episode, ImportConfig, ImportReport, MapReport, TimeSource, TopicMap, import,
    parse_map, read_episode,
};

/// How a connection's messages are serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Serialization {
    /// ROS 1: little-endian, packed, `uint32` lengths.
    Ros1,
    /// ROS 2's CDR (XCDR1) with its 4-byte encapsulation header: aligned primitives.
    Cdr,
    /// Another MCAP message encoding (protobuf, JSON, ...): listed, not decoded.
    Other,
}

/// One topic as a bag records it.
#[derive(Debug, Clone)]
pub struct Connection {
    /// The storage's own id for the connection (ROS 1 `conn`, MCAP channel, sqlite topic id).
    pub id: u32,
    pub topic: String,
    /// The message type as the bag names it (`sensor_msgs/JointState` in ROS 1,
    /// `sensor_msgs/msg/JointState` in ROS 2).
    pub msgtype: String,
    /// The message definition text, where the storage keeps one.
    pub definition: String,
    pub serialization: Serialization,
}

impl Connection {
    /// The type without ROS 2's `/msg/` part: `sensor_msgs/JointState`.
    pub fn type_name(&self) -> String {
        msg::normalize_type(&self.msgtype)
    }
}

/// Where a bag's messages are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    Ros1,
    Sqlite3,
    Mcap,
}

impl std::fmt::Display for Storage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Storage::Ros1 => "ROS 1 bag",
            Storage::Sqlite3 => "rosbag2 (sqlite3)",
            Storage::Mcap => "MCAP",
        })
    }
}

/// What a storage reader calls with each message: the storage's connection id, the log time (ns)
/// and the bytes.
pub(crate) type Emit<'a> = dyn FnMut(u32, i64, &[u8]) -> Result<()> + 'a;

/// One message: its connection, the recorder's log time (ns since the epoch) and its bytes.
pub struct RawMessage<'a> {
    pub connection: &'a Connection,
    pub log_time: i64,
    pub data: &'a [u8],
}

/// An open bag of any of the three kinds.
pub struct Bag {
    pub path: PathBuf,
    pub storage: Storage,
    pub connections: Vec<Connection>,
    inner: Inner,
}

enum Inner {
    Ros1(ros1::Ros1Bag),
    Rosbag2(rosbag2::Rosbag2),
    Mcap(mcap::McapFile),
}

impl Bag {
    /// Opens a ROS 1 `.bag` file, a rosbag2 directory (with `metadata.yaml`) or an `.mcap`
    /// file, and reads its connections.
    pub fn open(path: &Path) -> Result<Bag> {
        let (storage, inner) = if path.is_dir() {
            let b = rosbag2::Rosbag2::open(path)?;
            (b.storage(), Inner::Rosbag2(b))
        } else {
            let head = read_head(path)?;
            if head.starts_with(ros1::MAGIC) {
                (Storage::Ros1, Inner::Ros1(ros1::Ros1Bag::open(path)?))
            } else if head.starts_with(mcap::MAGIC) {
                (Storage::Mcap, Inner::Mcap(mcap::McapFile::open(path)?))
            } else {
                return Err(DataError::record(
                    path,
                    "byte 0",
                    "neither a ROS 1 bag (`#ROSBAG V2.0`) nor an MCAP file (`\\x89MCAP0`)",
                ));
            }
        };
        let connections = match &inner {
            Inner::Ros1(b) => b.connections.clone(),
            Inner::Rosbag2(b) => b.connections.clone(),
            Inner::Mcap(b) => b.connections.clone(),
        };
        Ok(Bag {
            path: path.to_path_buf(),
            storage,
            connections,
            inner,
        })
    }

    /// Calls `f` with every message of the connections `wanted` accepts, in storage order (log
    /// time order for rosbag2; chunk order, which recorders keep in time order, elsewhere).
    pub fn for_each(
        &self,
        wanted: &dyn Fn(&Connection) -> bool,
        f: &mut dyn FnMut(RawMessage<'_>) -> Result<()>,
    ) -> Result<()> {
        let ids: Vec<u32> = self
            .connections
            .iter()
            .filter(|c| wanted(c))
            .map(|c| c.id)
            .collect();
        if ids.is_empty() {
            return Ok(());
        }
        let by_id = |id: u32| self.connections.iter().find(|c| c.id == id);
        let mut emit = |id: u32, log_time: i64, data: &[u8]| -> Result<()> {
            match by_id(id) {
                Some(c) if ids.contains(&id) => f(RawMessage {
                    connection: c,
                    log_time,
                    data,
                }),
                _ => Ok(()),
            }
        };
        match &self.inner {
            Inner::Ros1(b) => b.for_each(&ids, &mut emit),
            Inner::Rosbag2(b) => b.for_each(&ids, &mut emit),
            Inner::Mcap(b) => b.for_each(&ids, &mut emit),
        }
    }
}

fn read_head(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut head = vec![0u8; 16];
    let n = f.read(&mut head).map_err(|e| DataError::io(path, e))?;
    head.truncate(n);
    Ok(head)
}

/// Maps a whole file read-only.
fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    // SAFETY: the map is read-only and the file is not modified while it is read; a bag being
    // recorded into would be, which is why a bag is converted after recording.
    unsafe { memmap2::Mmap::map(&f) }.map_err(|e| DataError::io(path, e))
}

/// Whether `path` is one bag: a `.bag` or `.mcap` file, or a directory with `metadata.yaml`.
pub fn is_bag(path: &Path) -> bool {
    if path.is_dir() {
        return path.join("metadata.yaml").is_file();
    }
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("bag") | Some("mcap")
    )
}

/// The bags of INPUT: INPUT itself when it is one, else the bags inside it in name order.
pub fn bag_paths(input: &Path) -> Result<Vec<PathBuf>> {
    if !input.exists() {
        return Err(DataError::io(
            input,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
        ));
    }
    if is_bag(input) {
        return Ok(vec![input.to_path_buf()]);
    }
    if !input.is_dir() {
        return Err(DataError::Invalid(format!(
            "{}: not a bag: expected a ROS 1 `.bag` file, an `.mcap` file, a rosbag2 directory \
             (with metadata.yaml) or a directory of those",
            input.display()
        )));
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(input).map_err(|e| DataError::io(input, e))? {
        let p = e.map_err(|e| DataError::io(input, e))?.path();
        if is_bag(&p) {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no bags inside (`.bag` files, `.mcap` files or rosbag2 directories with \
             metadata.yaml)",
            input.display()
        )));
    }
    Ok(out)
}

/// One topic of a bag, as `act-data topics` lists it.
#[derive(Debug, Clone, Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub msgtype: String,
    pub serialization: Serialization,
    pub messages: usize,
    /// Messages per second over the logged span.
    pub rate_hz: f64,
    /// First and last log time, in seconds since the epoch.
    pub start_s: f64,
    pub end_s: f64,
    /// Whether the type starts with a `std_msgs/Header` (its stamp is the message's time).
    pub header: bool,
    /// Whether `--map` can take it.
    pub supported: bool,
}

/// Every topic of a bag with its type, count, rate, span and header.
pub fn topics(bag: &Bag) -> Result<Vec<TopicSummary>> {
    let mut stats: std::collections::BTreeMap<u32, (usize, i64, i64)> = Default::default();
    bag.for_each(&|_| true, &mut |m| {
        let e = stats
            .entry(m.connection.id)
            .or_insert((0, i64::MAX, i64::MIN));
        e.0 += 1;
        e.1 = e.1.min(m.log_time);
        e.2 = e.2.max(m.log_time);
        Ok(())
    })?;
    let mut out: Vec<TopicSummary> = Vec::new();
    for c in &bag.connections {
        let (n, first, last) = stats.get(&c.id).copied().unwrap_or((0, 0, 0));
        // A topic can be recorded over several connections (publishers): one row per topic.
        if let Some(row) = out.iter_mut().find(|r| r.topic == c.topic) {
            row.messages += n;
            if n > 0 {
                row.start_s = row.start_s.min(first as f64 / 1e9);
                row.end_s = row.end_s.max(last as f64 / 1e9);
            }
            continue;
        }
        out.push(TopicSummary {
            topic: c.topic.clone(),
            msgtype: c.msgtype.clone(),
            serialization: c.serialization,
            messages: n,
            rate_hz: 0.0,
            start_s: first as f64 / 1e9,
            end_s: last as f64 / 1e9,
            header: msg::has_header(c),
            supported: msg::Kind::of(&c.type_name()).is_some(),
        });
    }
    for r in &mut out {
        let span = r.end_s - r.start_s;
        r.rate_hz = if r.messages > 1 && span > 0.0 {
            (r.messages - 1) as f64 / span
        } else {
            0.0
        };
    }
    out.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(out)
}

/// Little-endian reads with bounds checks, for the storage formats.
pub(crate) struct Le<'a> {
    pub buf: &'a [u8],
    pub pos: usize,
}

impl<'a> Le<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Le { buf, pos: 0 }
    }
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }
    pub fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.buf.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }
    pub fn u8(&mut self) -> Option<u8> {
        self.take(1).map(|b| b[0])
    }
    pub fn u16(&mut self) -> Option<u16> {
        self.take(2).map(|b| u16::from_le_bytes([b[0], b[1]]))
    }
    pub fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    pub fn u64(&mut self) -> Option<u64> {
        self.take(8)
            .map(|b| u64::from_le_bytes(b.try_into().expect("take(8) returns 8 bytes")))
    }
}
