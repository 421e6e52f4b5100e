//! ROS bags into LeRobot v3.0: each bag one episode, the mapped topics put on one clock at
//! `--fps` ([`crate::clock`]), everything else ignored.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Serialize;
use serde_json::json;

use super::msg::{self, Kind};
use super::{Bag, Connection, Serialization, Storage, bag_paths};
use crate::audit::SourceGap;
use crate::clock;
use crate::error::{DataError, Result};
use crate::info::{Dtype, Feature};
use crate::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};

/// The longest episode a bag may make, in seconds (a day: any recording is shorter).
pub const MAX_EPISODE_S: f64 = 24.0 * 3600.0;

/// Which clock a message's time is read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeSource {
    /// `header.stamp` where the type has a header (when the sensor saw it), else the log time.
    #[default]
    Header,
    /// The time the recorder logged each message.
    Log,
}

/// `--map TOPIC[.FIELD]=FEATURE`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TopicMap {
    pub topic: String,
    /// A part of the message (`velocity` of a JointState); None takes the type's default.
    pub field: Option<String>,
    pub feature: String,
}

/// Parses `TOPIC[.FIELD]=FEATURE` (ROS names have no dots, so a dot starts the field).
pub fn parse_map(s: &str) -> Result<TopicMap, String> {
    let (k, f) = s.split_once('=').ok_or_else(|| {
        format!("`{s}`: expected TOPIC[.FIELD]=FEATURE, e.g. /joint_states=observation.state")
    })?;
    let (topic, field) = match k.trim().split_once('.') {
        Some((t, f)) => (t, Some(f.to_string())),
        None => (k.trim(), None),
    };
    if topic.is_empty() || f.trim().is_empty() {
        return Err(format!("`{s}`: expected TOPIC[.FIELD]=FEATURE"));
    }
    let topic = if topic.starts_with('/') {
        topic.to_string()
    } else {
        format!("/{topic}")
    };
    Ok(TopicMap {
        topic,
        field,
        feature: f.trim().to_string(),
    })
}

#[derive(Debug, Clone)]
pub struct ImportConfig {
    pub fps: f64,
    /// The task of every frame (default: the input's name).
    pub task: Option<String>,
    pub maps: Vec<TopicMap>,
    pub time: TimeSource,
    /// A tick with no message of a topic within this many seconds is a dropped frame (default:
    /// two periods).
    pub max_gap: Option<f64>,
    /// Skip a bag that cannot be converted, with a warning, instead of failing.
    pub skip_bad: bool,
    pub image_storage: ImageStorage,
}

impl ImportConfig {
    /// The config checked (a positive fps, a topic mapped, a positive gap), and the gap in
    /// seconds that makes a dropped frame.
    fn checked_max_gap(&self) -> Result<f64> {
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(DataError::Invalid(format!(
                "--fps {}: expected a positive frequency",
                self.fps
            )));
        }
        if self.maps.is_empty() {
            return Err(DataError::Invalid(
                "no topic is mapped: give --map TOPIC[.FIELD]=FEATURE for each (`act-data topics BAG` lists them)".into(),
            ));
        }
        let gap = self.max_gap.unwrap_or(2.0 / self.fps);
        if !(gap > 0.0 && gap.is_finite()) {
            return Err(DataError::Invalid(format!(
                "--max-gap {gap}: expected a positive number of seconds"
            )));
        }
        Ok(gap)
    }

    pub fn new(fps: f64, maps: Vec<TopicMap>) -> Self {
        Self {
            fps,
            task: None,
            maps,
            time: TimeSource::Header,
            max_gap: None,
            skip_bad: false,
            image_storage: ImageStorage::Video,
        }
    }
}

/// One `--map` as it was imported.
#[derive(Debug, Clone, Serialize)]
pub struct MapReport {
    pub topic: String,
    pub field: Option<String>,
    pub feature: String,
    pub msgtype: String,
    /// `header` or `log`: where its times came from.
    pub stamp: TimeSource,
}

/// Ticks of an episode where a topic had no message within the gap.
#[derive(Debug, Clone, Serialize)]
pub struct DroppedFrames {
    pub episode: usize,
    pub bag: PathBuf,
    pub topic: String,
    pub frames: Vec<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub output: PathBuf,
    pub bags: Vec<PathBuf>,
    pub storage: Vec<Storage>,
    /// Bags left out with `--skip-bad`, and why.
    pub skipped: Vec<(PathBuf, String)>,
    pub episodes: usize,
    pub frames: usize,
    pub fps: f64,
    pub max_gap_s: f64,
    pub mapping: Vec<MapReport>,
    pub dropped: Vec<DroppedFrames>,
}

/// One mapped stream of a bag: its message times and payloads.
struct Stream {
    times: Vec<i64>,
    /// Numbers: `times.len()` rows of `dim`.
    values: Vec<f64>,
    dim: usize,
    names: Option<Vec<String>>,
    /// Cameras: the messages, decoded only at the ticks that take them.
    raw: Vec<Vec<u8>>,
}

/// Numeric features: `len` rows of `dim` values each, with their names where known.
pub type Numbers = BTreeMap<String, (Vec<f32>, usize, Option<Vec<String>>)>;

/// One bag on the dataset's clock, in memory: what becomes one episode.
pub struct Episode {
    pub numeric: Numbers,
    /// Cameras: `(height, width, RGB24 frames)`.
    pub images: BTreeMap<String, (usize, usize, Vec<u8>)>,
    /// Ticks of the grid.
    pub len: usize,
    /// Topics with the ticks where they had no message within the gap.
    pub dropped: Vec<(String, Vec<usize>)>,
    pub mapping: Vec<MapReport>,
    pub storage: Storage,
}

/// What a mapped topic is in one bag.
struct Source<'a> {
    map: &'a TopicMap,
    kind: Kind,
    field: String,
    connections: Vec<u32>,
    msgtype: String,
    serialization: Serialization,
}

fn resolve<'a>(bag: &Bag, maps: &'a [TopicMap]) -> Result<Vec<Source<'a>>> {
    let bad = |m: &TopicMap, msg: String| {
        DataError::Invalid(format!("{}: {}: {msg}", bag.path.display(), m.topic))
    };
    let mut out = Vec::new();
    for m in maps {
        let conns: Vec<&Connection> = bag
            .connections
            .iter()
            .filter(|c| c.topic == m.topic)
            .collect();
        let Some(first) = conns.first() else {
            let mut have: Vec<String> = bag
                .connections
                .iter()
                .map(|c| format!("{} ({})", c.topic, c.msgtype))
                .collect();
            have.sort();
            have.dedup();
            return Err(bad(
                m,
                format!("no such topic in the bag; it has {}", have.join(", ")),
            ));
        };
        let Some(kind) = Kind::of(&first.msgtype) else {
            return Err(bad(
                m,
                format!(
                    "type `{}` cannot be mapped (supported: {})",
                    first.msgtype,
                    msg::SUPPORTED
                ),
            ));
        };
        if first.serialization == Serialization::Other {
            return Err(bad(
                m,
                "its messages are neither ROS 1 nor CDR serialized".into(),
            ));
        }
        if conns
            .iter()
            .any(|c| msg::normalize_type(&c.msgtype) != first.type_name())
        {
            return Err(bad(m, "recorded with more than one message type".into()));
        }
        let field = match &m.field {
            None => kind.fields()[0].to_string(),
            Some(f) if kind.fields().contains(&f.as_str()) && !kind.is_image() => f.clone(),
            Some(f) => {
                return Err(bad(
                    m,
                    if kind.is_image() {
                        format!("`.{f}`: a camera topic takes no field")
                    } else {
                        format!(
                            "`{}` has no field `{f}` (fields: {})",
                            first.msgtype,
                            kind.fields().join(", ")
                        )
                    },
                ));
            }
        };
        let camera_feature = m.feature.starts_with("observation.images.");
        if kind.is_image() != camera_feature {
            return Err(bad(
                m,
                if kind.is_image() {
                    format!(
                        "a camera ({}) maps to observation.images.NAME, not `{}`",
                        first.msgtype, m.feature
                    )
                } else {
                    format!(
                        "`{}` is a camera name; {} is not a camera",
                        m.feature, first.msgtype
                    )
                },
            ));
        }
        out.push(Source {
            map: m,
            kind,
            field,
            connections: conns.iter().map(|c| c.id).collect(),
            msgtype: first.msgtype.clone(),
            serialization: first.serialization,
        });
    }
    Ok(out)
}

/// Puts a JointState's values in the first message's joint order.
fn reorder(
    values: Vec<f64>,
    names: &[String],
    order: &[String],
    n: usize,
) -> Result<Vec<f64>, String> {
    if names == order {
        return Ok(values);
    }
    order
        .iter()
        .map(|j| {
            names.iter().position(|k| k == j).map(|i| values[i]).ok_or_else(|| {
                format!("message {n}: joint `{j}` is missing (the first message has {order:?}, this one {names:?})")
            })
        })
        .collect()
}

fn read_streams(bag: &Bag, sources: &[Source<'_>], time: TimeSource) -> Result<Vec<Stream>> {
    let mut streams: Vec<Stream> = sources
        .iter()
        .map(|_| Stream {
            times: Vec::new(),
            values: Vec::new(),
            dim: 0,
            names: None,
            raw: Vec::new(),
        })
        .collect();
    let wanted = |c: &Connection| sources.iter().any(|s| s.connections.contains(&c.id));
    bag.for_each(&wanted, &mut |m| {
        for (s, st) in sources.iter().zip(streams.iter_mut()) {
            if !s.connections.contains(&m.connection.id) {
                continue;
            }
            let n = st.times.len();
            let fail =
                |e: String| DataError::record(&bag.path, format!("{} message {n}", s.map.topic), e);
            let stamp = match time {
                TimeSource::Header => msg::stamp(s.kind, m.data, s.serialization).map_err(fail)?,
                TimeSource::Log => None,
            };
            st.times.push(stamp.unwrap_or(m.log_time));
            if s.kind.is_image() {
                st.raw.push(m.data.to_vec());
                continue;
            }
            let (v, names) =
                msg::numbers(s.kind, &s.field, m.data, s.serialization).map_err(fail)?;
            // The first message fixes the layout (and a JointState's joint order).
            let v = if n == 0 {
                st.dim = v.len();
                st.names = names;
                v
            } else {
                match (&st.names, names) {
                    (Some(order), Some(names)) if s.kind == Kind::JointState => {
                        reorder(v, &names, order, n).map_err(fail)?
                    }
                    _ => v,
                }
            };
            if v.len() != st.dim {
                return Err(fail(format!(
                    "{} values, the first message has {}",
                    v.len(),
                    st.dim
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(fail(format!("non-finite value {} at index {i}", v[i])));
            }
            st.values.extend(v);
        }
        Ok(())
    })?;
    for (s, st) in sources.iter().zip(&streams) {
        if st.times.is_empty() {
            return Err(DataError::Invalid(format!(
                "{}: {}: no messages",
                bag.path.display(),
                s.map.topic
            )));
        }
        // A driver that never fills in the header leaves every stamp at zero.
        if time == TimeSource::Header && s.kind.has_header() && st.times.iter().all(|&t| t == 0) {
            return Err(DataError::Invalid(format!(
                "{}: {}: every header stamp is zero (the publisher does not stamp its messages); convert with --time log",
                bag.path.display(),
                s.map.topic
            )));
        }
    }
    // Sort by time: stamps need not arrive in order.
    for st in &mut streams {
        let mut idx: Vec<usize> = (0..st.times.len()).collect();
        idx.sort_by_key(|&i| st.times[i]);
        if idx.windows(2).all(|w| w[0] < w[1]) {
            continue;
        }
        st.times = idx.iter().map(|&i| st.times[i]).collect();
        if st.dim > 0 {
            st.values = idx
                .iter()
                .flat_map(|&i| st.values[i * st.dim..(i + 1) * st.dim].to_vec())
                .collect();
        }
        if !st.raw.is_empty() {
            let mut raw: Vec<Option<Vec<u8>>> =
                std::mem::take(&mut st.raw).into_iter().map(Some).collect();
            st.raw = idx
                .iter()
                .map(|&i| raw[i].take().unwrap_or_default())
                .collect();
        }
    }
    Ok(streams)
}

/// The camera frames at `picks`, decoded on every core straight into one buffer.
fn decode_frames(
    bag: &Path,
    s: &Source<'_>,
    raw: &[Vec<u8>],
    picks: &[usize],
) -> Result<(usize, usize, Vec<u8>)> {
    let decode = |i: usize| {
        msg::image(s.kind, &raw[i], s.serialization)
            .map_err(|e| DataError::record(bag, format!("{} message {i}", s.map.topic), e))
    };
    let Some(&first) = picks.first() else {
        return Ok((0, 0, Vec::new()));
    };
    let (h, w, px) = decode(first)?;
    let size = px.len();
    let mut out = vec![0u8; size * picks.len()];
    out[..size].copy_from_slice(&px);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = picks.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = out
            .chunks_mut(size * per)
            .zip(picks.chunks(per))
            .enumerate()
            .map(|(c, (slots, picks))| {
                let decode = &decode;
                scope.spawn(move || -> Result<()> {
                    for (k, (slot, &i)) in slots.chunks_mut(size).zip(picks).enumerate() {
                        if c == 0 && k == 0 {
                            continue; // decoded above
                        }
                        let (fh, fw, px) = decode(i)?;
                        if (fh, fw) != (h, w) {
                            return Err(DataError::record(
                                bag,
                                format!("{} message {i}", s.map.topic),
                                format!(
                                    "a {fw}x{fh} frame; the camera's first frame is {w}x{h}: its size must not change"
                                ),
                            ));
                        }
                        slot.copy_from_slice(&px);
                    }
                    Ok(())
                })
            })
            .collect();
        handles.into_iter().try_for_each(|h| {
            h.join()
                .unwrap_or_else(|_| Err(DataError::Invalid("a decoder thread panicked".into())))
        })
    })?;
    Ok((h, w, out))
}

/// Reads one bag and puts its mapped topics on the `cfg.fps` clock, without writing anything.
pub fn read_episode(path: &Path, cfg: &ImportConfig) -> Result<Episode> {
    let max_gap = (cfg.checked_max_gap()? * 1e9).round() as i64;
    convert_bag(path, cfg, max_gap)
}

fn convert_bag(path: &Path, cfg: &ImportConfig, max_gap: i64) -> Result<Episode> {
    let bag = Bag::open(path)?;
    let sources = resolve(&bag, &cfg.maps)?;
    let streams = read_streams(&bag, &sources, cfg.time)?;
    // One span per topic (a topic mapped twice counts once).
    let mut spans: BTreeMap<&str, (i64, i64)> = BTreeMap::new();
    for (s, st) in sources.iter().zip(&streams) {
        spans.insert(&s.map.topic, (st.times[0], st.times[st.times.len() - 1]));
    }
    let span_list: Vec<(i64, i64)> = spans.values().copied().collect();
    let list = || {
        spans
            .iter()
            .map(|(t, (a, b))| format!("{t} {:.3}-{:.3} s", *a as f64 / 1e9, *b as f64 / 1e9))
            .collect::<Vec<String>>()
            .join(", ")
    };
    // The grid is sized by the stamps, which come from the file: a wrong clock (a stamp years
    // off) would otherwise ask for billions of frames.
    let start = span_list.iter().map(|s| s.0).max().unwrap_or(0);
    let end = span_list.iter().map(|s| s.1).min().unwrap_or(0);
    if (end as f64 - start as f64) / 1e9 > MAX_EPISODE_S {
        return Err(DataError::Invalid(format!(
            "{}: the mapped topics overlap for {:.1} hours, more than an episode's {} (a clock or stamp far off?): {}",
            path.display(),
            (end - start) as f64 / 3.6e12,
            MAX_EPISODE_S / 3600.0,
            list()
        )));
    }
    let ticks = clock::grid(&span_list, cfg.fps).ok_or_else(|| {
        DataError::Invalid(format!(
            "{}: the mapped topics do not overlap in time: {}",
            path.display(),
            list()
        ))
    })?;
    let mut ep = Episode {
        numeric: BTreeMap::new(),
        images: BTreeMap::new(),
        len: ticks.len(),
        dropped: Vec::new(),
        mapping: Vec::new(),
        storage: bag.storage,
    };
    let mut seen_topics: Vec<&str> = Vec::new();
    for (s, st) in sources.iter().zip(&streams) {
        ep.mapping.push(MapReport {
            topic: s.map.topic.clone(),
            field: (!s.kind.is_image()).then(|| s.field.clone()),
            feature: s.map.feature.clone(),
            msgtype: s.msgtype.clone(),
            stamp: if cfg.time == TimeSource::Header && s.kind.has_header() {
                TimeSource::Header
            } else {
                TimeSource::Log
            },
        });
        if !seen_topics.contains(&s.map.topic.as_str()) {
            seen_topics.push(&s.map.topic);
            let d = clock::dropped(&st.times, &ticks, max_gap);
            if !d.is_empty() {
                ep.dropped.push((s.map.topic.clone(), d));
            }
        }
        if s.kind.is_image() {
            if ep.images.contains_key(&s.map.feature) {
                return Err(DataError::Invalid(format!(
                    "`{}` is mapped from two cameras; give each its own observation.images.NAME",
                    s.map.feature
                )));
            }
            let picks = clock::nearest(&st.times, &ticks);
            let frames = decode_frames(path, s, &st.raw, &picks)?;
            ep.images.insert(s.map.feature.clone(), frames);
            continue;
        }
        let v = clock::interpolate(&st.times, &st.values, st.dim, &ticks);
        let names = st.names.clone().unwrap_or_else(|| {
            (0..st.dim)
                .map(|i| format!("{}[{i}]", s.map.topic))
                .collect()
        });
        match ep.numeric.get_mut(&s.map.feature) {
            // Several topics to one feature: concatenated per frame, in --map order.
            Some((acc, dim, acc_names)) => {
                let merged: Vec<f32> = acc
                    .chunks_exact(*dim)
                    .zip(v.chunks_exact(st.dim.max(1)))
                    .flat_map(|(a, b)| a.iter().chain(b).copied().collect::<Vec<f32>>())
                    .collect();
                *acc = merged;
                *dim += st.dim;
                if let Some(n) = acc_names {
                    n.extend(names);
                }
            }
            None => {
                ep.numeric
                    .insert(s.map.feature.clone(), (v, st.dim, Some(names)));
            }
        }
    }
    Ok(ep)
}

/// The features the first episode fixes: numbers with their names, cameras with their size.
fn features_of(ep: &Episode, maps: &[TopicMap]) -> IndexMap<String, Feature> {
    let mut out = IndexMap::new();
    for m in maps {
        if out.contains_key(&m.feature) {
            continue;
        }
        if let Some((h, w, _)) = ep.images.get(&m.feature) {
            out.insert(m.feature.clone(), Feature::new(Dtype::Video, &[*h, *w, 3]));
        } else if let Some((_, dim, names)) = ep.numeric.get(&m.feature) {
            out.insert(
                m.feature.clone(),
                Feature {
                    names: names
                        .as_ref()
                        .map_or(serde_json::Value::Null, |n| json!({ "motors": n })),
                    ..Feature::new(Dtype::Float32, &[*dim])
                },
            );
        }
    }
    out
}

fn check_layout(
    ep: &Episode,
    features: &IndexMap<String, Feature>,
    first: &Path,
) -> Result<(), String> {
    for (k, f) in features {
        let got = if let Some((h, w, _)) = ep.images.get(k) {
            vec![*h, *w, 3]
        } else if let Some((_, d, _)) = ep.numeric.get(k) {
            vec![*d]
        } else {
            return Err(format!("`{k}` is missing"));
        };
        if got != f.shape {
            return Err(format!(
                "`{k}` has shape {got:?}, the first bag ({}) {:?}",
                first.display(),
                f.shape
            ));
        }
    }
    Ok(())
}

/// Converts every bag of `input` (one bag, or a directory of them) into a LeRobot v3.0 dataset at
/// `out`.
pub fn import(input: &Path, out: &Path, cfg: &ImportConfig) -> Result<ImportReport> {
    let max_gap_s = cfg.checked_max_gap()?;
    let max_gap = (max_gap_s * 1e9).round() as i64;
    let bags = bag_paths(input)?;
    let task = cfg.task.clone().unwrap_or_else(|| {
        input
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "ROS bag".into())
    });
    let bar = crate::progress::bar(bags.len() as u64, "bags", "converting");
    // A long bag is one step of the bar: the ticks keep its stage on screen (and in a log).
    bar.enable_steady_tick(std::time::Duration::from_secs(1));
    let mut writer: Option<(DatasetWriter, IndexMap<String, Feature>, PathBuf)> = None;
    let mut report = ImportReport {
        output: out.to_path_buf(),
        bags: Vec::new(),
        storage: Vec::new(),
        skipped: Vec::new(),
        episodes: 0,
        frames: 0,
        fps: cfg.fps,
        max_gap_s,
        mapping: Vec::new(),
        dropped: Vec::new(),
    };
    for path in &bags {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        bar.set_message(format!("{name}: reading and decoding"));
        let result = convert_bag(path, cfg, max_gap).and_then(|ep| {
            if let Some((_, features, first)) = &writer {
                check_layout(&ep, features, first)
                    .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
            }
            Ok(ep)
        });
        let ep = match result {
            Ok(ep) => ep,
            Err(e) if cfg.skip_bad => {
                bar.suspend(|| tracing::warn!("skipping {}: {e}", path.display()));
                report.skipped.push((path.clone(), e.to_string()));
                bar.inc(1);
                continue;
            }
            Err(e) => return Err(e),
        };
        let w = match &mut writer {
            Some((w, _, _)) => w,
            None => {
                // The first bag fixes the features.
                let features = features_of(&ep, &cfg.maps);
                let mut wc = WriterConfig::new(cfg.fps, features.clone());
                wc.image_storage = cfg.image_storage;
                report.mapping = ep.mapping.clone();
                let created = DatasetWriter::create(out, wc)?;
                &mut writer.insert((created, features, path.clone())).0
            }
        };
        let episode = report.episodes;
        for (topic, frames) in &ep.dropped {
            report.dropped.push(DroppedFrames {
                episode,
                bag: path.clone(),
                topic: topic.clone(),
                frames: frames.clone(),
            });
        }
        w.add_source_gaps(
            ep.dropped
                .iter()
                .map(|(topic, frames)| SourceGap {
                    episode_index: episode,
                    stream: topic.clone(),
                    frames: frames.clone(),
                })
                .collect(),
        );
        bar.set_message(format!("{name}: writing {} frames", ep.len));
        w.add_episode(EpisodeData {
            tasks: vec![task.clone(); ep.len],
            numeric: ep
                .numeric
                .into_iter()
                .map(|(k, (v, _, _))| (k, v))
                .collect(),
            images: ep.images.into_iter().map(|(k, (_, _, v))| (k, v)).collect(),
            timestamps: None,
        })
        .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
        report.episodes += 1;
        report.frames += ep.len;
        report.bags.push(path.clone());
        report.storage.push(ep.storage);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let Some((mut w, _, _)) = writer else {
        return Err(DataError::Invalid(format!(
            "{}: no bag could be converted ({} skipped)",
            input.display(),
            report.skipped.len()
        )));
    };
    w.set_notes(card_notes(&report));
    report.output = w.finish()?;
    Ok(report)
}

/// What the dataset card says about where the data came from and how it was timed.
fn card_notes(r: &ImportReport) -> Vec<String> {
    let mut kinds: Vec<String> = r.storage.iter().map(|s| s.to_string()).collect();
    kinds.sort();
    kinds.dedup();
    let names: Vec<String> = r
        .bags
        .iter()
        .map(|b| {
            format!(
                "`{}`",
                b.file_name()
                    .map(|n| n.to_string_lossy())
                    .unwrap_or_default()
            )
        })
        .collect();
    let mut notes = vec![format!(
        "Converted by `act-data convert --from rosbag` from {} bags ({}), one episode each: {}.",
        r.bags.len(),
        kinds.join(", "),
        names.join(", ")
    )];
    for m in &r.mapping {
        notes.push(format!(
            "`{}`{} ({}) -> `{}`, times from {}.",
            m.topic,
            m.field
                .as_ref()
                .map(|f| format!(" {f}"))
                .unwrap_or_default(),
            m.msgtype,
            m.feature,
            match m.stamp {
                TimeSource::Header => "the header stamps",
                TimeSource::Log => "the bag's log times",
            }
        ));
    }
    notes.push(format!(
        "Resampled to {} fps: a uniform grid from the latest first message to the earliest last message of the mapped topics, both ends included; numbers linearly interpolated between the two messages around each tick, cameras the frame nearest in time.",
        r.fps
    ));
    if r.dropped.is_empty() {
        notes.push(format!(
            "No dropped frames: every tick had a message of every topic within {:.1} ms.",
            r.max_gap_s * 1e3
        ));
    }
    for d in &r.dropped {
        notes.push(format!(
            "Dropped frames: episode {} (`{}`): `{}` had no message within {:.1} ms at {} frames ({}); they hold the interpolation across the hole.",
            d.episode,
            d.bag.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
            d.topic,
            r.max_gap_s * 1e3,
            d.frames.len(),
            clock::runs_text(&d.frames)
        ));
    }
    for (b, why) in &r.skipped {
        notes.push(format!("Skipped `{}`: {why}", b.display()));
    }
    notes
}
