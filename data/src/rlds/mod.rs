//! RLDS, the episode format of Open X-Embodiment, RT-X and Octo, as TFDS stores it: a dataset
//! directory `NAME/VERSION/` with `dataset_info.json`, `features.json` and TFRecord shards, one
//! `tf.train.Example` per episode with its steps flattened under `steps/...`.
//!
//! - [`import`] (`act-data convert --from rlds`): RLDS into a LeRobot v3.0 dataset;
//! - [`export`] (`act-data export --to rlds`): a LeRobot dataset into a directory that
//!   `tfds.builder_from_directory` reads;
//! - [`tfrecord`], [`example`] and [`features`]: the file framing, the protobuf messages and the
//!   TFDS feature tree they rest on.

pub mod dataset_dir;
pub mod example;
pub mod export;
pub mod features;
pub mod import;
pub mod tfrecord;

pub use export::{ExportConfig, ExportReport, ImageFormat, export};
pub use import::{ImportConfig, ImportReport, import, parse_map};
