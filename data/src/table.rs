//! Parquet in and out: reading LeRobot's columns into flat typed buffers, and the arrow schema
//! helpers the writer uses. Every error names the file and the column.

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, LargeBinaryArray, RecordBatch,
    StructArray,
};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{DataError, Result};

/// Reads a whole parquet file into one record batch. The parquet crate panics on some corrupt
/// files (a dictionary page missing, a negative column length): those panics come back as errors
/// that name the file.
pub fn read_parquet(path: &Path) -> Result<RecordBatch> {
    crate::error::no_panic(|| read_parquet_unguarded(path)).unwrap_or_else(|what| {
        Err(DataError::parquet(
            path,
            format!("the file is corrupt (the parquet reader failed: {what})"),
        ))
    })
}

fn read_parquet_unguarded(path: &Path) -> Result<RecordBatch> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| DataError::parquet(path, e))?;
    let schema = builder.schema().clone();
    let reader = builder
        .with_batch_size(1 << 16)
        .build()
        .map_err(|e| DataError::parquet(path, e))?;
    let mut batches = Vec::new();
    for b in reader {
        batches.push(b.map_err(|e| DataError::parquet(path, e))?);
    }
    arrow_select::concat::concat_batches(&schema, &batches).map_err(|e| DataError::parquet(path, e))
}

/// A parquet file's batch together with its path, so column lookups can say where they failed.
pub struct Columns<'a> {
    pub path: &'a Path,
    pub batch: &'a RecordBatch,
}

impl<'a> Columns<'a> {
    pub fn new(path: &'a Path, batch: &'a RecordBatch) -> Self {
        Self { path, batch }
    }

    pub fn len(&self) -> usize {
        self.batch.num_rows()
    }

    pub fn is_empty(&self) -> bool {
        self.batch.num_rows() == 0
    }

    pub fn has(&self, name: &str) -> bool {
        self.batch.column_by_name(name).is_some()
    }

    pub fn get(&self, name: &str) -> Result<&'a ArrayRef> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| DataError::field(self.path, name, "column missing"))
    }

    fn err(&self, name: &str, msg: impl Into<String>) -> DataError {
        DataError::field(self.path, name, msg)
    }

    /// A numeric column as f64 scalars, one per row (int or float; bool as 0/1).
    pub fn scalars_f64(&self, name: &str) -> Result<Vec<f64>> {
        let a = self.get(name)?;
        let a = unwrap_singleton_list(a);
        check_no_nulls(self, name, a.as_ref())?;
        numbers_f64(&a)
            .ok_or_else(|| self.err(name, format!("expected a number, found {}", a.data_type())))
    }

    pub fn scalars_i64(&self, name: &str) -> Result<Vec<i64>> {
        let a = self.get(name)?;
        let a = unwrap_singleton_list(a);
        check_no_nulls(self, name, a.as_ref())?;
        Ok(match a.data_type() {
            DataType::Int64 => a.as_primitive::<Int64Type>().values().to_vec(),
            DataType::Int32 => a
                .as_primitive::<Int32Type>()
                .values()
                .iter()
                .map(|&v| v as i64)
                .collect(),
            t => return Err(self.err(name, format!("expected an integer, found {t}"))),
        })
    }

    /// A vector feature (fixed-size list, list or scalar column) flattened row-major to f32,
    /// checking every row has `width` values.
    pub fn vectors_f32(&self, name: &str, width: usize) -> Result<Vec<f32>> {
        let a = self.get(name)?;
        check_no_nulls(self, name, a.as_ref())?;
        let (values, row_len): (ArrayRef, Option<Vec<usize>>) = match a.data_type() {
            DataType::FixedSizeList(_, n) => {
                let l: &FixedSizeListArray = a.as_fixed_size_list();
                if *n as usize != width {
                    return Err(self.err(
                        name,
                        format!("rows hold {n} values, info.json shape says {width}"),
                    ));
                }
                (sliced_values_fixed(l), None)
            }
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                let lens = l.offsets().lengths().collect();
                (
                    sliced_values_list(
                        l.values(),
                        l.offsets()[0] as usize,
                        l.offsets()[l.len()] as usize,
                    ),
                    Some(lens),
                )
            }
            DataType::LargeList(_) => {
                let l = a.as_list::<i64>();
                let lens = l.offsets().lengths().collect();
                (
                    sliced_values_list(
                        l.values(),
                        l.offsets()[0] as usize,
                        l.offsets()[l.len()] as usize,
                    ),
                    Some(lens),
                )
            }
            _ => (a.clone(), None),
        };
        if let Some(lens) = row_len
            && let Some((row, &n)) = lens.iter().enumerate().find(|(_, n)| **n != width)
        {
            return Err(self.err(
                name,
                format!("row {row} holds {n} values, info.json shape says {width}"),
            ));
        }
        check_no_nulls(self, name, values.as_ref())?;
        let out: Vec<f32> = match values.data_type() {
            DataType::Float32 => values.as_primitive::<Float32Type>().values().to_vec(),
            t => numbers_f64(&values)
                .ok_or_else(|| self.err(name, format!("expected numbers, found {t}")))?
                .into_iter()
                .map(|v| v as f32)
                .collect(),
        };
        if out.len() != width * self.len() {
            return Err(self.err(
                name,
                format!(
                    "{} values for {} rows, info.json shape says {width} per row",
                    out.len(),
                    self.len()
                ),
            ));
        }
        Ok(out)
    }

    pub fn strings(&self, name: &str) -> Result<Vec<String>> {
        let a = self.get(name)?;
        strings_of(a)
            .ok_or_else(|| self.err(name, format!("expected strings, found {}", a.data_type())))
    }

    /// A list-of-strings column (the episodes table's `tasks`).
    pub fn string_lists(&self, name: &str) -> Result<Vec<Vec<String>>> {
        let a = self.get(name)?;
        let bad = || {
            self.err(
                name,
                format!("expected a list of strings, found {}", a.data_type()),
            )
        };
        let (offsets, values): (Vec<usize>, ArrayRef) = match a.data_type() {
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                (
                    l.offsets().iter().map(|&o| o as usize).collect(),
                    l.values().clone(),
                )
            }
            DataType::LargeList(_) => {
                let l = a.as_list::<i64>();
                (
                    l.offsets().iter().map(|&o| o as usize).collect(),
                    l.values().clone(),
                )
            }
            _ => return Err(bad()),
        };
        let flat = strings_of(&values).ok_or_else(bad)?;
        Ok(offsets
            .windows(2)
            .map(|w| flat[w[0]..w[1]].to_vec())
            .collect())
    }

    /// Encoded image bytes of an `image` feature (HF datasets' struct {bytes, path}).
    pub fn image_bytes(&self, name: &str) -> Result<Vec<Vec<u8>>> {
        let a = self.get(name)?;
        let bytes_col: ArrayRef = match a.data_type() {
            DataType::Struct(_) => {
                let s: &StructArray = a.as_struct();
                s.column_by_name("bytes")
                    .ok_or_else(|| self.err(name, "image struct has no `bytes` field"))?
                    .clone()
            }
            DataType::Binary | DataType::LargeBinary => a.clone(),
            t => return Err(self.err(name, format!("expected an image struct, found {t}"))),
        };
        check_no_nulls(self, name, bytes_col.as_ref())?;
        if let Some(b) = bytes_col.as_any().downcast_ref::<BinaryArray>() {
            return Ok((0..b.len()).map(|i| b.value(i).to_vec()).collect());
        }
        if let Some(b) = bytes_col.as_any().downcast_ref::<LargeBinaryArray>() {
            return Ok((0..b.len()).map(|i| b.value(i).to_vec()).collect());
        }
        Err(self.err(name, "image `bytes` is not binary"))
    }
}

/// The values of a primitive numeric (or boolean, as 0/1) array as f64; None for other types.
fn numbers_f64(a: &ArrayRef) -> Option<Vec<f64>> {
    Some(match a.data_type() {
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Int64 => a
            .as_primitive::<Int64Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Int32 => a
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        DataType::Boolean => {
            let b: &BooleanArray = a.as_boolean();
            (0..b.len()).map(|i| b.value(i) as u8 as f64).collect()
        }
        _ => return None,
    })
}

fn check_no_nulls(cols: &Columns, name: &str, a: &dyn Array) -> Result<()> {
    if a.null_count() > 0 {
        return Err(cols.err(name, format!("{} null values", a.null_count())));
    }
    Ok(())
}

/// Shape [1] features are sometimes stored as one-element lists; treat them as scalars.
fn unwrap_singleton_list(a: &ArrayRef) -> ArrayRef {
    match a.data_type() {
        DataType::FixedSizeList(_, 1) => sliced_values_fixed(a.as_fixed_size_list()),
        _ => a.clone(),
    }
}

fn sliced_values_fixed(l: &FixedSizeListArray) -> ArrayRef {
    let n = l.value_length() as usize;
    l.values().slice(l.offset() * n, l.len() * n)
}

fn sliced_values_list(values: &ArrayRef, start: usize, end: usize) -> ArrayRef {
    values.slice(start, end - start)
}

fn strings_of(a: &ArrayRef) -> Option<Vec<String>> {
    match a.data_type() {
        DataType::Utf8 => Some(
            a.as_string::<i32>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::LargeUtf8 => Some(
            a.as_string::<i64>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::Utf8View => Some(
            a.as_string_view()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        _ => None,
    }
}

/// Writes a record batch as a parquet file (snappy, as pandas/pyarrow write them), atomically.
pub fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    use parquet::arrow::ArrowWriter;
    use parquet::basic::Compression;
    use parquet::file::properties::WriterProperties;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| DataError::io(dir, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(
        tmp.reopen().map_err(|e| DataError::io(path, e))?,
        batch.schema(),
        Some(props),
    )
    .map_err(|e| DataError::parquet_write(path, e))?;
    w.write(batch)
        .map_err(|e| DataError::parquet_write(path, e))?;
    w.close().map_err(|e| DataError::parquet_write(path, e))?;
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}
