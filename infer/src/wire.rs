//! openpi's wire format (openpi_client/msgpack_numpy.py): msgpack values, with each numpy array a
//! map of **bin** keys `__ndarray__` (true), `data` (the raw bytes), `dtype` (numpy's dtype string,
//! `<f4`, `|u1`...) and `shape` (an array of integers), and each numpy scalar a map with
//! `__npgeneric__`, `data` (a msgpack number) and `dtype`. Decoding borrows the frame's bytes
//! (rmpv's `ValueRef`), so a camera image is read where it arrived; nothing is ever turned into
//! code.

use rmpv::{Value, ValueRef};

/// Maximum nesting accepted in a frame (observations are a map of arrays: depth 3).
pub const MAX_DEPTH: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Uint,
    Int,
    Float,
}

/// A numpy dtype: kind, item size, byte order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    pub kind: Kind,
    pub size: usize,
    pub big_endian: bool,
}

impl Dtype {
    pub const U8: Dtype = Dtype {
        kind: Kind::Uint,
        size: 1,
        big_endian: false,
    };
    pub const F32: Dtype = Dtype {
        kind: Kind::Float,
        size: 4,
        big_endian: false,
    };
    pub const F64: Dtype = Dtype {
        kind: Kind::Float,
        size: 8,
        big_endian: false,
    };

    /// numpy's `dtype.str`: `<f4`, `>f8`, `|u1`, `=i4`...
    pub fn parse(s: &str) -> Result<Self, String> {
        let bad =
            || format!("dtype `{s}` is not a numeric numpy dtype string (such as `<f4` or `|u1`)");
        let mut chars = s.chars();
        let order = chars.next().ok_or_else(bad)?;
        let big_endian = match order {
            '<' | '|' => false,
            '=' => cfg!(target_endian = "big"),
            '>' => true,
            _ => return Err(bad()),
        };
        let kind = match chars.next().ok_or_else(bad)? {
            'b' => Kind::Bool,
            'u' => Kind::Uint,
            'i' => Kind::Int,
            'f' => Kind::Float,
            _ => return Err(bad()),
        };
        let size: usize = chars.as_str().parse().map_err(|_| bad())?;
        if !matches!(size, 1 | 2 | 4 | 8) || (kind == Kind::Float && size == 1) {
            return Err(bad());
        }
        Ok(Self {
            kind,
            size,
            big_endian: big_endian && size > 1,
        })
    }

    pub fn name(&self) -> String {
        let order = if self.size == 1 {
            '|'
        } else if self.big_endian {
            '>'
        } else {
            '<'
        };
        let kind = match self.kind {
            Kind::Bool => 'b',
            Kind::Uint => 'u',
            Kind::Int => 'i',
            Kind::Float => 'f',
        };
        format!("{order}{kind}{}", self.size)
    }
}

/// A numpy array as it arrived: its bytes borrowed from the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ArrayRef<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: std::borrow::Cow<'a, [u8]>,
}

impl ArrayRef<'_> {
    /// The values as f32 (float dtypes only: an integer array is not silently taken as floats).
    pub fn to_f32(&self) -> Result<Vec<f32>, String> {
        let d = &self.data;
        let be = self.dtype.big_endian;
        match (self.dtype.kind, self.dtype.size) {
            (Kind::Float, 4) => Ok(d
                .chunks_exact(4)
                .map(|b| {
                    let b = [b[0], b[1], b[2], b[3]];
                    if be {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                })
                .collect()),
            (Kind::Float, 8) => Ok(d
                .chunks_exact(8)
                .map(|b| {
                    let b: [u8; 8] = [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
                    (if be {
                        f64::from_be_bytes(b)
                    } else {
                        f64::from_le_bytes(b)
                    }) as f32
                })
                .collect()),
            (Kind::Float, 2) => Ok(d
                .chunks_exact(2)
                .map(|b| {
                    let bits = if be {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    };
                    f16_to_f32(bits)
                })
                .collect()),
            _ => Err(format!(
                "dtype {}, expected a float dtype",
                self.dtype.name()
            )),
        }
    }
}

/// IEEE half precision to single.
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: normalize.
            let mut e = 127 - 15 + 1;
            let mut f = f;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | (e << 23) | ((f & 0x3ff) << 13)
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 127 - 15) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// A map entry by key, whether the key came as bin (openpi's arrays) or str.
pub fn get<'a, 'v>(map: &'v [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'v ValueRef<'a>> {
    map.iter()
        .find(|(k, _)| key_str(k) == Some(key))
        .map(|(_, v)| v)
}

/// A map key as text (str or bin keys).
pub fn key_str<'v>(k: &'v ValueRef<'_>) -> Option<&'v str> {
    match k {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// What kind of msgpack value this is, for error messages.
pub fn describe(v: &ValueRef) -> String {
    match v {
        ValueRef::Nil => "nil".into(),
        ValueRef::Boolean(b) => format!("the boolean {b}"),
        ValueRef::Integer(i) => format!("the integer {i}"),
        ValueRef::F32(x) => format!("the float {x}"),
        ValueRef::F64(x) => format!("the float {x}"),
        ValueRef::String(_) => "a string".into(),
        ValueRef::Binary(b) => format!("{} raw bytes", b.len()),
        ValueRef::Array(a) => format!("a list of {} items", a.len()),
        ValueRef::Map(m) => match array(v) {
            Some(Ok(a)) => format!("an array {} of shape {:?}", a.dtype.name(), a.shape),
            _ => format!("a map of {} entries", m.len()),
        },
        ValueRef::Ext(t, _) => format!("a msgpack extension of type {t}"),
    }
}

/// The array a value encodes: None when it is not an `__ndarray__` / `__npgeneric__` map, an
/// error when it claims to be one and is malformed. A plain msgpack list of numbers is read as a
/// 1-D float64 array, so a client without numpy can send vectors.
pub fn array<'a>(v: &ValueRef<'a>) -> Option<Result<ArrayRef<'a>, String>> {
    match v {
        ValueRef::Map(m) => {
            if get(m, "__ndarray__").is_some() {
                Some(ndarray(m))
            } else if get(m, "__npgeneric__").is_some() {
                Some(npgeneric(m))
            } else {
                None
            }
        }
        ValueRef::Array(items) => {
            let mut data = Vec::with_capacity(items.len() * 8);
            for (i, x) in items.iter().enumerate() {
                let f = number(x)
                    .ok_or_else(|| format!("item {i} is {}, expected a number", describe(x)));
                match f {
                    Ok(f) => data.extend_from_slice(&f.to_le_bytes()),
                    Err(e) => return Some(Err(e)),
                }
            }
            Some(Ok(ArrayRef {
                dtype: Dtype::F64,
                shape: vec![items.len()],
                data: data.into(),
            }))
        }
        _ => None,
    }
}

fn number(v: &ValueRef) -> Option<f64> {
    match v {
        ValueRef::F32(x) => Some(*x as f64),
        ValueRef::F64(x) => Some(*x),
        ValueRef::Integer(i) => i.as_f64(),
        _ => None,
    }
}

fn dtype_of(m: &[(ValueRef, ValueRef)]) -> Result<Dtype, String> {
    match get(m, "dtype") {
        Some(ValueRef::String(s)) => Dtype::parse(s.as_str().unwrap_or("?")),
        Some(ValueRef::Binary(b)) => Dtype::parse(std::str::from_utf8(b).unwrap_or("?")),
        Some(other) => Err(format!("`dtype` is {}, expected a string", describe(other))),
        None => Err("the array lacks `dtype`".into()),
    }
}

fn ndarray<'a>(m: &[(ValueRef<'a>, ValueRef<'a>)]) -> Result<ArrayRef<'a>, String> {
    let dtype = dtype_of(m)?;
    let shape = match get(m, "shape") {
        Some(ValueRef::Array(dims)) => dims
            .iter()
            .map(|d| match d {
                ValueRef::Integer(i) => i
                    .as_u64()
                    .map(|x| x as usize)
                    .ok_or_else(|| format!("shape holds {i}")),
                other => Err(format!("shape holds {}", describe(other))),
            })
            .collect::<Result<Vec<_>, _>>()?,
        Some(other) => return Err(format!("`shape` is {}, expected a list", describe(other))),
        None => return Err("the array lacks `shape`".into()),
    };
    let data: &'a [u8] = match get(m, "data") {
        Some(ValueRef::Binary(b)) => b,
        Some(other) => return Err(format!("`data` is {}, expected bytes", describe(other))),
        None => return Err("the array lacks `data`".into()),
    };
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .and_then(|n| n.checked_mul(dtype.size))
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    if n != data.len() {
        return Err(format!(
            "shape {shape:?} of {} needs {n} bytes, `data` holds {}",
            dtype.name(),
            data.len()
        ));
    }
    Ok(ArrayRef {
        dtype,
        shape,
        data: data.into(),
    })
}

/// A numpy scalar, as a 0-d float64 array (its value travels as a msgpack number).
fn npgeneric<'a>(m: &[(ValueRef<'a>, ValueRef<'a>)]) -> Result<ArrayRef<'a>, String> {
    dtype_of(m)?;
    let x = get(m, "data")
        .and_then(number)
        .ok_or("the numpy scalar's `data` is not a number")?;
    Ok(ArrayRef {
        dtype: Dtype::F64,
        shape: Vec::new(),
        data: x.to_le_bytes().to_vec().into(),
    })
}

/// A float32 array as openpi packs it (bin keys), little-endian.
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    raw_array(Dtype::F32, shape, data)
}

/// A uint8 array as openpi packs it.
pub fn u8_array(shape: &[usize], values: Vec<u8>) -> Value {
    raw_array(Dtype::U8, shape, values)
}

fn raw_array(dtype: Dtype, shape: &[usize], data: Vec<u8>) -> Value {
    let bin = |s: &str| Value::Binary(s.as_bytes().to_vec());
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::String(dtype.name().into())),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::String(k.into()), v))
            .collect(),
    )
}

pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// One frame's top-level value, borrowing the frame.
pub fn decode(frame: &[u8]) -> Result<ValueRef<'_>, String> {
    let mut rd = frame;
    let v = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| format!("not valid msgpack ({e})"))?;
    if !rd.is_empty() {
        return Err(format!(
            "not one msgpack value: {} bytes follow the first value",
            rd.len()
        ));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtypes_parse_and_print() {
        for s in ["<f4", "<f8", "|u1", ">f4", "<i8", "|b1", "<f2"] {
            assert_eq!(Dtype::parse(s).unwrap().name(), s);
        }
        for s in ["", "f4", "<c8", "<f1", "<U10", "|O", "<f4x"] {
            assert!(Dtype::parse(s).is_err(), "{s}");
        }
    }

    #[test]
    fn arrays_round_trip() {
        let v = f32_array(&[2, 3], &[1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]);
        let bytes = encode(&v);
        let back = decode(&bytes).unwrap();
        let a = array(&back).unwrap().unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.to_f32().unwrap(), vec![1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]);
        let big = ArrayRef {
            dtype: Dtype::parse(">f8").unwrap(),
            shape: vec![1],
            data: 2.5f64.to_be_bytes().to_vec().into(),
        };
        assert_eq!(big.to_f32().unwrap(), vec![2.5]);
        let half = ArrayRef {
            dtype: Dtype::parse("<f2").unwrap(),
            shape: vec![3],
            data: [0x3c00u16, 0xc000, 0x0001]
                .iter()
                .flat_map(|h| h.to_le_bytes())
                .collect::<Vec<u8>>()
                .into(),
        };
        let h = half.to_f32().unwrap();
        assert_eq!(&h[..2], &[1.0, -2.0]);
        assert!((h[2] - 5.960_464_5e-8).abs() < 1e-12);
    }

    #[test]
    fn malformed_arrays_are_errors() {
        let bin = |s: &str| Value::Binary(s.as_bytes().to_vec());
        let short = Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(vec![0; 7])),
            (bin("dtype"), Value::String("<f4".into())),
            (bin("shape"), Value::Array(vec![Value::from(2)])),
        ]);
        let bytes = encode(&short);
        let e = array(&decode(&bytes).unwrap()).unwrap().unwrap_err();
        assert!(e.contains("needs 8 bytes"), "{e}");
        assert!(decode(&[]).is_err());
        assert!(decode(&[0xdc, 0x00]).is_err(), "a truncated array16 header");
        assert!(
            decode(&[0xc4, 0x05, 1, 2]).is_err(),
            "bin8 shorter than its length"
        );
        assert!(decode(&[0x90, 0x90]).unwrap_err().contains("follow"));
        // A msgpack array nested deeper than MAX_DEPTH.
        let deep = vec![0x91u8; 40];
        assert!(decode(&deep).is_err());
    }
}
