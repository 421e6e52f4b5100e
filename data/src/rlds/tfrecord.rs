//! TFRecord framing: each record is `u64 length (LE)`, the masked CRC32C of those 8 bytes, the
//! data, then the masked CRC32C of the data (TensorFlow's `core/lib/io/record_writer.cc`).

use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

const MASK_DELTA: u32 = 0xa282_ead8;

/// TensorFlow's masked CRC32C: the CRC rotated right by 15 bits plus a constant, so a CRC of
/// data that itself holds CRCs does not degenerate.
pub fn masked_crc(data: &[u8]) -> u32 {
    crc32c::crc32c(data)
        .rotate_right(15)
        .wrapping_add(MASK_DELTA)
}

/// Appends one record; returns the bytes written (the data plus 16 of framing).
pub fn write_record(out: &mut impl Write, data: &[u8]) -> io::Result<u64> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc(data).to_le_bytes())?;
    Ok(data.len() as u64 + 16)
}

/// The records of one TFRecord file, in order, each CRC checked.
pub struct Records<R> {
    input: R,
    path: PathBuf,
    index: usize,
    offset: u64,
    done: bool,
}

impl Records<io::BufReader<std::fs::File>> {
    pub fn open(path: &Path) -> Result<Self> {
        let f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        Ok(Self::new(io::BufReader::with_capacity(1 << 20, f), path))
    }
}

impl<R: Read> Records<R> {
    pub fn new(input: R, path: &Path) -> Self {
        Self {
            input,
            path: path.to_path_buf(),
            index: 0,
            offset: 0,
            done: false,
        }
    }

    fn bad(&self, message: String) -> DataError {
        DataError::field(
            &self.path,
            format!("record {}", self.index),
            format!("{message} (at byte {})", self.offset),
        )
    }

    /// Reads exactly `buf.len()` bytes; `Ok(false)` at a clean end of file before the first byte.
    fn fill(&mut self, buf: &mut [u8], what: &str, at_start: bool) -> Result<bool> {
        let mut got = 0;
        while got < buf.len() {
            match self.input.read(&mut buf[got..]) {
                Ok(0) if got == 0 && at_start => return Ok(false),
                Ok(0) => {
                    return Err(self.bad(format!(
                        "truncated: the file ends {got} bytes into the record's {what} ({} bytes)",
                        buf.len()
                    )));
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(DataError::io(&self.path, e)),
            }
        }
        Ok(true)
    }

    fn next_record(&mut self) -> Result<Option<Vec<u8>>> {
        let mut head = [0u8; 12];
        if !self.fill(&mut head, "length", true)? {
            return Ok(None);
        }
        let len_bytes: [u8; 8] = head[..8].try_into().expect("8 bytes");
        let crc = u32::from_le_bytes(head[8..].try_into().expect("4 bytes"));
        if masked_crc(&len_bytes) != crc {
            return Err(self.bad(
                "the length's CRC does not match: the file is corrupt or not a TFRecord file"
                    .into(),
            ));
        }
        let len = u64::from_le_bytes(len_bytes);
        // A record is one episode; anything past 4 GiB is corruption the CRC missed.
        if len > 1 << 32 {
            return Err(self.bad(format!("a record of {len} bytes")));
        }
        let mut data = vec![0u8; len as usize];
        self.fill(&mut data, "data", false)?;
        let mut tail = [0u8; 4];
        self.fill(&mut tail, "data CRC", false)?;
        if masked_crc(&data) != u32::from_le_bytes(tail) {
            return Err(self.bad(format!(
                "the data's CRC does not match ({len} bytes): the record is corrupt"
            )));
        }
        self.index += 1;
        self.offset += len + 16;
        Ok(Some(data))
    }
}

impl<R: Read> Iterator for Records<R> {
    type Item = Result<Vec<u8>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let r = self.next_record().transpose();
        if !matches!(r, Some(Ok(_))) {
            self.done = true;
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The masked CRC of TensorFlow's own test vector: crc32c("123456789") = 0xe3069283.
    #[test]
    fn crc_matches_the_crc32c_check_value() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(MASK_DELTA)
        );
    }

    #[test]
    fn records_round_trip_and_corruption_is_named() {
        let mut buf = Vec::new();
        for r in [&b"first"[..], b"", b"third record"] {
            write_record(&mut buf, r).unwrap();
        }
        let path = Path::new("x.tfrecord");
        let got: Vec<Vec<u8>> = Records::new(&buf[..], path).map(|r| r.unwrap()).collect();
        assert_eq!(
            got,
            vec![b"first".to_vec(), vec![], b"third record".to_vec()]
        );

        let mut bad = buf.clone();
        let at = 21 + 16 + 12 + 3; // inside the third record's data
        bad[at] ^= 1;
        let err = Records::new(&bad[..], path)
            .find_map(|r| r.err())
            .unwrap()
            .to_string();
        assert!(err.contains("record 2") && err.contains("CRC"), "{err}");

        let cut = &buf[..buf.len() - 2];
        let err = Records::new(cut, path)
            .find_map(|r| r.err())
            .unwrap()
            .to_string();
        assert!(
            err.contains("record 2") && err.contains("truncated"),
            "{err}"
        );
    }
}
