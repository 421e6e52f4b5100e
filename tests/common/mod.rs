//! Helpers shared by the workspace integration tests.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A tensor recorded by tests/interop/make_fixtures.py.
#[derive(Debug, Clone)]
pub enum Expected {
    F32(Vec<usize>, Vec<f32>),
    I64(Vec<usize>, Vec<i64>),
    Bool(Vec<usize>, Vec<bool>),
    U8(Vec<usize>, Vec<u8>),
}

impl Expected {
    pub fn shape(&self) -> &[usize] {
        match self {
            Expected::F32(s, _)
            | Expected::I64(s, _)
            | Expected::Bool(s, _)
            | Expected::U8(s, _) => s,
        }
    }
}

/// Every tensor of a safetensors fixture by name.
pub fn load_expected_flat(name: &str) -> BTreeMap<String, Expected> {
    let path = fixtures().join(name);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&bytes).expect("valid safetensors");
    st.tensors()
        .into_iter()
        .map(|(name, view)| (name, to_expected(&view)))
        .collect()
}

fn to_expected(view: &safetensors::tensor::TensorView<'_>) -> Expected {
    let shape = view.shape().to_vec();
    let d = view.data();
    match view.dtype() {
        Dtype::F32 => Expected::F32(
            shape,
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        Dtype::I64 => Expected::I64(
            shape,
            d.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        Dtype::BOOL => Expected::Bool(shape, d.iter().map(|&b| b != 0).collect()),
        Dtype::U8 => Expected::U8(shape, d.to_vec()),
        other => panic!("unexpected dtype {other:?}"),
    }
}

/// Frame index -> key -> tensor, from an `expected` safetensors file.
pub fn load_expected(name: &str) -> BTreeMap<usize, BTreeMap<String, Expected>> {
    let mut out: BTreeMap<usize, BTreeMap<String, Expected>> = BTreeMap::new();
    for (name, t) in load_expected_flat(name) {
        let (i, key) = name.split_once('/').expect("i/key");
        out.entry(i.parse().expect("frame index"))
            .or_default()
            .insert(key.to_string(), t);
    }
    out
}

/// Copies a fixture dataset into a fresh temp dir, so a test can damage it.
pub fn copy_fixture(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dst = tmp.path().join(name);
    copy_dir(&fixtures().join(name), &dst);
    (tmp, dst)
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}
