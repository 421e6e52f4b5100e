//! The message types a robot dataset is made of, decoded from ROS 1 serialization and from
//! CDR without a ROS install: `sensor_msgs/JointState`, `std_msgs/Float32MultiArray` and
//! `Float64MultiArray`, `sensor_msgs/Image` and `CompressedImage`, `geometry_msgs/PoseStamped`
//! and `TwistStamped`.
//!
//! The two serializations differ in three ways: CDR starts with a 4-byte encapsulation header
//! (which also gives the byte order) and aligns each primitive to its size, counted from after
//! that header; a CDR string's length counts its NUL terminator; ROS 1's `std_msgs/Header`
//! starts with a `seq` and its `time` is two uint32, where ROS 2's is an int32 and a uint32.

use super::{Connection, Serialization};

/// `sensor_msgs/msg/JointState` -> `sensor_msgs/JointState`.
pub fn normalize_type(t: &str) -> String {
    t.replacen("/msg/", "/", 1)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    JointState,
    Float32MultiArray,
    Float64MultiArray,
    Image,
    CompressedImage,
    PoseStamped,
    TwistStamped,
}

pub const SUPPORTED: &str = "sensor_msgs/JointState, std_msgs/Float32MultiArray, \
    std_msgs/Float64MultiArray, sensor_msgs/Image, sensor_msgs/CompressedImage, \
    geometry_msgs/PoseStamped, geometry_msgs/TwistStamped";

/// The `sensor_msgs/Image` encodings a camera can have.
pub const IMAGE_ENCODINGS: &str = "rgb8, bgr8, rgba8, bgra8, mono8";

impl Kind {
    /// The kind of a type name (either spelling).
    pub fn of(msgtype: &str) -> Option<Kind> {
        Some(match normalize_type(msgtype).as_str() {
            "sensor_msgs/JointState" => Kind::JointState,
            "std_msgs/Float32MultiArray" => Kind::Float32MultiArray,
            "std_msgs/Float64MultiArray" => Kind::Float64MultiArray,
            "sensor_msgs/Image" => Kind::Image,
            "sensor_msgs/CompressedImage" => Kind::CompressedImage,
            "geometry_msgs/PoseStamped" => Kind::PoseStamped,
            "geometry_msgs/TwistStamped" => Kind::TwistStamped,
            _ => return None,
        })
    }

    pub fn has_header(self) -> bool {
        !matches!(self, Kind::Float32MultiArray | Kind::Float64MultiArray)
    }

    pub fn is_image(self) -> bool {
        matches!(self, Kind::Image | Kind::CompressedImage)
    }

    /// The parts `--map TOPIC.FIELD` can pick; the first is the default.
    pub fn fields(self) -> &'static [&'static str] {
        match self {
            Kind::JointState => &["position", "velocity", "effort"],
            Kind::Float32MultiArray | Kind::Float64MultiArray => &["data"],
            Kind::PoseStamped => &["pose", "position", "orientation"],
            Kind::TwistStamped => &["twist", "linear", "angular"],
            Kind::Image | Kind::CompressedImage => &[""],
        }
    }
}

/// Whether a connection's messages start with a `std_msgs/Header` (so carry a stamp): known
/// types by name, others by the first field of their definition.
pub fn has_header(c: &Connection) -> bool {
    if let Some(k) = Kind::of(&c.msgtype) {
        return k.has_header();
    }
    c.definition
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
        .and_then(|l| l.split_whitespace().next())
        .is_some_and(|t| matches!(t, "Header" | "std_msgs/Header" | "std_msgs/msg/Header"))
}

/// A cursor over one message.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Where CDR alignment counts from (after the encapsulation header).
    origin: usize,
    cdr: bool,
    big_endian: bool,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Reader<'a> {
    pub fn new(data: &'a [u8], serialization: Serialization) -> R<Self> {
        match serialization {
            Serialization::Ros1 => Ok(Reader {
                buf: data,
                pos: 0,
                origin: 0,
                cdr: false,
                big_endian: false,
            }),
            Serialization::Cdr => {
                let head = data.get(..4).ok_or("shorter than the CDR header")?;
                let big_endian = match (head[0], head[1]) {
                    (0, 0) => true,
                    (0, 1) => false,
                    (a, b) => {
                        return Err(format!(
                            "CDR encapsulation {a:#04x}{b:02x}: expected plain CDR (0x0000 or 0x0001)"
                        ));
                    }
                };
                Ok(Reader {
                    buf: data,
                    pos: 4,
                    origin: 4,
                    cdr: true,
                    big_endian,
                })
            }
            Serialization::Other => Err("not ROS 1 or CDR serialized".into()),
        }
    }

    fn align(&mut self, n: usize) {
        if self.cdr {
            let off = self.pos - self.origin;
            self.pos += (n - off % n) % n;
        }
    }

    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        let end = self.pos.checked_add(n).ok_or("length overflows")?;
        let s = self.buf.get(self.pos..end).ok_or_else(|| {
            format!(
                "cut off: {n} bytes wanted at byte {} of {}",
                self.pos,
                self.buf.len()
            )
        })?;
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> R<[u8; N]> {
        self.align(N);
        let mut b: [u8; N] = self.take(N)?.try_into().map_err(|_| "short read")?;
        if self.big_endian {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    pub fn u32(&mut self) -> R<u32> {
        self.array::<4>().map(u32::from_le_bytes)
    }
    pub fn i32(&mut self) -> R<i32> {
        self.array::<4>().map(i32::from_le_bytes)
    }
    pub fn f64(&mut self) -> R<f64> {
        self.array::<8>().map(f64::from_le_bytes)
    }

    /// A sequence length, checked against what is left so that a corrupt length cannot size an
    /// allocation.
    fn len(&mut self, elem: usize) -> R<usize> {
        let n = self.u32()? as usize;
        let left = self.buf.len() - self.pos.min(self.buf.len());
        if n.saturating_mul(elem.max(1)) > left {
            return Err(format!(
                "a sequence of {n} elements does not fit in the {left} bytes left"
            ));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> R<String> {
        let n = self.len(1)?;
        let mut b = self.take(n)?;
        if self.cdr {
            b = b.strip_suffix(&[0]).unwrap_or(b);
        }
        Ok(String::from_utf8_lossy(b).into_owned())
    }

    pub fn strings(&mut self) -> R<Vec<String>> {
        let n = self.len(4)?;
        (0..n).map(|_| self.string()).collect()
    }

    pub fn bytes(&mut self) -> R<&'a [u8]> {
        let n = self.len(1)?;
        self.take(n)
    }

    pub fn f64s(&mut self) -> R<Vec<f64>> {
        let n = self.len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn f32s(&mut self) -> R<Vec<f64>> {
        let n = self.len(4)?;
        (0..n)
            .map(|_| self.array::<4>().map(|b| f64::from(f32::from_le_bytes(b))))
            .collect()
    }

    /// `time` (ROS 1: uint32 sec, nsec) or `builtin_interfaces/Time` (int32 sec, uint32
    /// nanosec), in ns.
    pub fn time(&mut self) -> R<i64> {
        let sec = if self.cdr {
            i64::from(self.i32()?)
        } else {
            i64::from(self.u32()?)
        };
        let nsec = i64::from(self.u32()?);
        Ok(sec * 1_000_000_000 + nsec)
    }

    /// `std_msgs/Header`: its stamp.
    pub fn header(&mut self) -> R<i64> {
        if !self.cdr {
            self.u32()?; // seq
        }
        let stamp = self.time()?;
        self.string()?; // frame_id
        Ok(stamp)
    }
}

/// The stamp of a message whose type has a header.
pub fn stamp(kind: Kind, data: &[u8], serialization: Serialization) -> R<Option<i64>> {
    if !kind.has_header() {
        return Ok(None);
    }
    Reader::new(data, serialization)?.header().map(Some)
}

/// A numeric message's values for `field`, with the names they carry (JointState's joints).
pub fn numbers(
    kind: Kind,
    field: &str,
    data: &[u8],
    serialization: Serialization,
) -> R<(Vec<f64>, Option<Vec<String>>)> {
    let mut r = Reader::new(data, serialization)?;
    if kind.has_header() {
        r.header()?;
    }
    let xyz = |r: &mut Reader<'_>, n: usize| (0..n).map(|_| r.f64()).collect::<R<Vec<f64>>>();
    let names = |n: &[&str]| Some(n.iter().map(|s| s.to_string()).collect());
    Ok(match kind {
        Kind::JointState => {
            let joints = r.strings()?;
            let position = r.f64s()?;
            let velocity = r.f64s()?;
            let effort = r.f64s()?;
            let v = match field {
                "velocity" => velocity,
                "effort" => effort,
                _ => position,
            };
            if v.len() != joints.len() {
                return Err(format!(
                    "{} {field} values for {} joints ({:?})",
                    v.len(),
                    joints.len(),
                    joints
                ));
            }
            (v, Some(joints))
        }
        Kind::Float32MultiArray | Kind::Float64MultiArray => {
            let dims = r.len(12)?;
            for _ in 0..dims {
                r.string()?; // label
                r.u32()?; // size
                r.u32()?; // stride
            }
            let offset = r.u32()? as usize;
            let v = if kind == Kind::Float32MultiArray {
                r.f32s()?
            } else {
                r.f64s()?
            };
            let v = v.get(offset..).ok_or("data_offset past the data")?.to_vec();
            (v, None)
        }
        Kind::PoseStamped => {
            let v = xyz(&mut r, 7)?;
            match field {
                "position" => (v[..3].to_vec(), names(&["x", "y", "z"])),
                "orientation" => (v[3..].to_vec(), names(&["qx", "qy", "qz", "qw"])),
                _ => (v, names(&["x", "y", "z", "qx", "qy", "qz", "qw"])),
            }
        }
        Kind::TwistStamped => {
            let v = xyz(&mut r, 6)?;
            match field {
                "linear" => (v[..3].to_vec(), names(&["vx", "vy", "vz"])),
                "angular" => (v[3..].to_vec(), names(&["wx", "wy", "wz"])),
                _ => (v, names(&["vx", "vy", "vz", "wx", "wy", "wz"])),
            }
        }
        Kind::Image | Kind::CompressedImage => return Err("a camera, not numbers".into()),
    })
}

/// A camera message as packed RGB24 `(height, width, pixels)`.
pub fn image(kind: Kind, data: &[u8], serialization: Serialization) -> R<(usize, usize, Vec<u8>)> {
    let mut r = Reader::new(data, serialization)?;
    r.header()?;
    if kind == Kind::CompressedImage {
        let format = r.string()?;
        let bytes = r.bytes()?;
        // zune-jpeg (the image crate's decoder) rather than jpeg-decoder: 1.2 against 1.9 ms a
        // 480x640 frame on one core, where jpeg-decoder also starts worker threads per frame.
        // Both are within 0.2 levels of libjpeg-turbo on average.
        let img = image::load_from_memory(bytes)
            .map_err(|e| format!("CompressedImage (format `{format}`): {e}"))?
            .into_rgb8();
        let (w, h) = img.dimensions();
        return Ok((h as usize, w as usize, img.into_raw()));
    }
    let h = r.u32()? as usize;
    let w = r.u32()? as usize;
    let encoding = r.string()?;
    let _big = r.u8()?;
    let step = r.u32()? as usize;
    let pixels = r.bytes()?;
    let channels = match encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => {
            return Err(format!(
                "image encoding `{other}` is not supported (supported: {IMAGE_ENCODINGS})"
            ));
        }
    };
    // The sizes come from the message: checked before they size anything.
    let row = w * channels;
    let need = step
        .checked_mul(h.saturating_sub(1))
        .and_then(|n| n.checked_add(row));
    if step < row || need.is_none_or(|n| pixels.len() < n) {
        return Err(format!(
            "{w}x{h} {encoding} with step {step} does not fit the {} bytes of the message",
            pixels.len()
        ));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &pixels[y * step..y * step + w * channels];
        match encoding.as_str() {
            "rgb8" => rgb.extend_from_slice(row),
            "bgr8" => row
                .chunks_exact(3)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            "rgba8" => row
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&p[..3])),
            "bgra8" => row
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => row.iter().for_each(|&v| rgb.extend_from_slice(&[v, v, v])),
        }
    }
    Ok((h, w, rgb))
}
