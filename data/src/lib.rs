//! act-data: LeRobot datasets for ACT.
//!
//! - [`LeRobotDataset`] reads v3.0 and v2.1 datasets (metadata, the frame table, camera frames
//!   from mp4 through ffmpeg or from PNG inside the parquet).
//! - [`writer::DatasetWriter`] writes v3.0 datasets from episodes held in memory.
//! - [`stats`] holds normalization statistics in LeRobot's format; [`dataset_stats`] computes them
//!   for a dataset the way LeRobot does.
//! - [`chunk`] and [`sample`] build the training sample of a frame: observations, the action chunk
//!   and `action_is_pad`, under LeRobot's batch key names.
//! - [`cache::FrameCache`] decodes camera frames once into a memory-mapped store.
//! - [`batch::BatchLoader`] stacks samples into batches on worker threads, in a seeded order.
//! - [`audit`] checks timestamps (jitter, gaps, counts, drift); [`repair`] fixes or rejects
//!   episodes into a new dataset; `aloha` (feature `hdf5`) imports ALOHA HDF5 episodes; [`card`]
//!   writes the dataset card; [`validate`] judges the normalized actions.
//! - [`rlds`] converts RLDS (TFDS TFRecord) datasets to LeRobot and back.
//! - [`rosbag`] converts ROS 1 and ROS 2 bags (sqlite3, MCAP) to LeRobot, putting the topics on
//!   one clock with [`clock`]; [`numpy`] imports `.npz` episodes.

#[cfg(feature = "hdf5")]
pub mod aloha;
pub mod audit;
pub mod batch;
pub mod cache;
pub mod card;
pub mod chunk;
pub mod cli;
pub mod clock;
pub mod dataset;
pub mod dataset_stats;
pub mod error;
pub mod info;
pub mod mutate;
pub mod numpy;
pub mod plot;
pub mod progress;
pub mod repair;
pub mod rlds;
pub mod rosbag;
pub mod sample;
pub mod stats;
pub mod synthetic;
pub mod table;
pub mod tmpfs;
pub mod validate;
pub mod video;
pub mod writer;

pub use dataset::{Episode, LeRobotDataset};
pub use error::{DataError, Result};
pub use info::{DatasetInfo, Dtype, Feature};
pub use stats::{DatasetStats, FeatureStats};
