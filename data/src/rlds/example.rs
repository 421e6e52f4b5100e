//! `tf.train.Example` (tensorflow/core/example/example.proto and feature.proto) as prost
//! messages, written from the .proto definitions: TFDS stores each RLDS episode as one Example,
//! its steps flattened into lists under keys such as `steps/observation/state`.

use std::collections::BTreeMap;

#[derive(Clone, PartialEq, prost::Message)]
pub struct Example {
    #[prost(message, optional, tag = "1")]
    pub features: Option<Features>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Features {
    /// A map in the .proto; ordered here so that what we write is the same bytes every run.
    #[prost(btree_map = "string, message", tag = "1")]
    pub feature: BTreeMap<String, Feature>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Feature {
    #[prost(oneof = "Kind", tags = "1, 2, 3")]
    pub kind: Option<Kind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
pub enum Kind {
    #[prost(message, tag = "1")]
    BytesList(BytesList),
    #[prost(message, tag = "2")]
    FloatList(FloatList),
    #[prost(message, tag = "3")]
    Int64List(Int64List),
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct BytesList {
    #[prost(bytes = "vec", repeated, tag = "1")]
    pub value: Vec<Vec<u8>>,
}

/// `repeated float value = 1 [packed = true]`: prost packs repeated scalars by default.
#[derive(Clone, PartialEq, prost::Message)]
pub struct FloatList {
    #[prost(float, repeated, tag = "1")]
    pub value: Vec<f32>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Int64List {
    #[prost(int64, repeated, tag = "1")]
    pub value: Vec<i64>,
}

impl Feature {
    pub fn floats(value: Vec<f32>) -> Self {
        Self {
            kind: Some(Kind::FloatList(FloatList { value })),
        }
    }
    pub fn ints(value: Vec<i64>) -> Self {
        Self {
            kind: Some(Kind::Int64List(Int64List { value })),
        }
    }
    pub fn bytes(value: Vec<Vec<u8>>) -> Self {
        Self {
            kind: Some(Kind::BytesList(BytesList { value })),
        }
    }

    /// What the feature holds, for error messages.
    pub fn kind_name(&self) -> &'static str {
        match &self.kind {
            Some(Kind::BytesList(_)) => "bytes_list",
            Some(Kind::FloatList(_)) => "float_list",
            Some(Kind::Int64List(_)) => "int64_list",
            None => "an empty feature",
        }
    }
}
