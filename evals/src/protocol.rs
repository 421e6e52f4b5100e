//! The simulator's wire format (evals/sim/server.py): a frame is a u32 little-endian length N,
//! then N bytes holding a u32 LE header length H, an H-byte JSON header, and a body of the
//! tensors the header's `"tensors"` lists (`{"name", "dtype": "f64"|"u8", "shape"}`), back to back.
//! Numbers travel as binary f64, so nothing is rounded on the way.

use std::collections::BTreeMap;
use std::io::{Read, Write};

use serde_json::{Value, json};

use crate::EvalError;

#[derive(Debug, Clone, PartialEq)]
pub enum Data {
    F64(Vec<f64>),
    U8(Vec<u8>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Data,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub header: Value,
    pub tensors: BTreeMap<String, Tensor>,
}

/// Frames above this are refused (a 4-camera 480x640 reply is under 4 MB).
const MAX_FRAME: usize = 256 << 20;

pub fn write_frame(
    w: &mut impl Write,
    header: &Value,
    tensors: &[(&str, &[f64])],
) -> std::io::Result<()> {
    let mut h = header.clone();
    let specs: Vec<Value> = tensors
        .iter()
        .map(|(n, v)| json!({"name": n, "dtype": "f64", "shape": [v.len()]}))
        .collect();
    if let Some(o) = h.as_object_mut() {
        o.insert("tensors".into(), Value::Array(specs));
    }
    let hb = serde_json::to_vec(&h).map_err(std::io::Error::other)?;
    let body: usize = tensors.iter().map(|(_, v)| v.len() * 8).sum();
    let mut buf = Vec::with_capacity(8 + hb.len() + body);
    buf.extend_from_slice(&((4 + hb.len() + body) as u32).to_le_bytes());
    buf.extend_from_slice(&(hb.len() as u32).to_le_bytes());
    buf.extend_from_slice(&hb);
    for (_, v) in tensors {
        for x in *v {
            buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    w.write_all(&buf)?;
    w.flush()
}

/// Reads one frame; Ok(None) at a clean end of stream.
pub fn read_frame(r: &mut impl Read) -> Result<Option<Message>, EvalError> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(EvalError::Protocol(format!("reading a frame: {e}"))),
    }
    let n = u32::from_le_bytes(len) as usize;
    if !(4..=MAX_FRAME).contains(&n) {
        return Err(EvalError::Protocol(format!("frame of {n} bytes")));
    }
    let mut data = vec![0u8; n];
    r.read_exact(&mut data)
        .map_err(|e| EvalError::Protocol(format!("a frame of {n} bytes was cut short: {e}")))?;
    let hl = u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as usize;
    if 4 + hl > n {
        return Err(EvalError::Protocol(format!(
            "header of {hl} bytes in a frame of {n}"
        )));
    }
    let header: Value = serde_json::from_slice(&data[4..4 + hl])
        .map_err(|e| EvalError::Protocol(format!("header is not JSON: {e}")))?;
    let mut tensors = BTreeMap::new();
    let mut off = 4 + hl;
    let specs = header
        .get("tensors")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    for s in specs {
        let name = s
            .get("name")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string();
        let shape: Vec<usize> = s
            .get("shape")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(Value::as_u64)
                    .map(|x| x as usize)
                    .collect()
            })
            .unwrap_or_default();
        let count: usize = shape.iter().product();
        let dtype = s.get("dtype").and_then(Value::as_str).unwrap_or("");
        let size = match dtype {
            "f64" => count * 8,
            "u8" => count,
            other => return Err(EvalError::Protocol(format!("`{name}`: dtype {other:?}"))),
        };
        let bytes = data.get(off..off + size).ok_or_else(|| {
            EvalError::Protocol(format!(
                "`{name}` runs past the frame ({size} bytes at {off} of {n})"
            ))
        })?;
        let d = if dtype == "f64" {
            Data::F64(
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                    .collect(),
            )
        } else {
            Data::U8(bytes.to_vec())
        };
        off += size;
        tensors.insert(name, Tensor { shape, data: d });
    }
    Ok(Some(Message { header, tensors }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_bad_frames_are_errors() {
        let mut buf = Vec::new();
        write_frame(
            &mut buf,
            &json!({"cmd": "step"}),
            &[("action", &[0.1, -2.5, 1e-300])],
        )
        .unwrap();
        let m = read_frame(&mut buf.as_slice()).unwrap().unwrap();
        assert_eq!(m.header["cmd"], "step");
        assert_eq!(m.tensors["action"].data, Data::F64(vec![0.1, -2.5, 1e-300]));
        assert!(read_frame(&mut &buf[..buf.len() - 3]).is_err());
        assert!(read_frame(&mut &[][..]).unwrap().is_none());
    }
}
