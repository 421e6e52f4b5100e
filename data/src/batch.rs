//! Batching: samples stacked into batches on worker threads, in a seeded shuffled order, handed to
//! the training loop as burn tensors.
//!
//! Worker `w` builds batches `w, w+W, w+2W, ...` and sends them down its own bounded channel; the
//! consumer reads batch `n` from channel `n % W`. The order is therefore the same for any number of
//! workers, and prefetching is bounded.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::thread::JoinHandle;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use crossbeam_channel::{Receiver, bounded};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::chunk::ChunkConfig;
use crate::dataset::LeRobotDataset;
use crate::error::{DataError, Result};
use crate::sample::{FrameSource, HostData, HostTensor, build_sample};

/// A stacked batch on the host: every key of the samples with a leading batch axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub size: usize,
    pub entries: BTreeMap<String, HostTensor>,
}

impl Batch {
    /// Stacks samples that share keys and shapes.
    pub fn stack(samples: Vec<BTreeMap<String, HostTensor>>) -> Result<Self> {
        let size = samples.len();
        let mut it = samples.into_iter();
        let first = it
            .next()
            .ok_or_else(|| DataError::Invalid("empty batch".into()))?;
        let mut entries: BTreeMap<String, HostTensor> = first
            .into_iter()
            .map(|(k, mut t)| {
                t.shape.insert(0, size);
                (k, t)
            })
            .collect();
        for s in it {
            for (k, t) in s {
                let dst = entries
                    .get_mut(&k)
                    .ok_or_else(|| DataError::Invalid(format!("sample has extra key `{k}`")))?;
                if dst.shape[1..] != t.shape[..] {
                    return Err(DataError::Invalid(format!(
                        "`{k}`: shape {:?} differs from the batch's {:?}",
                        t.shape,
                        &dst.shape[1..]
                    )));
                }
                match (&mut dst.data, t.data) {
                    (HostData::F32(a), HostData::F32(b)) => a.extend(b),
                    (HostData::I64(a), HostData::I64(b)) => a.extend(b),
                    (HostData::Bool(a), HostData::Bool(b)) => a.extend(b),
                    _ => return Err(DataError::Invalid(format!("`{k}`: mixed dtypes"))),
                }
            }
        }
        Ok(Self { size, entries })
    }

    fn entry<const D: usize>(&self, key: &str) -> Result<&HostTensor> {
        let t = self.entries.get(key).ok_or_else(|| {
            DataError::Invalid(format!(
                "batch has no `{key}` (has {:?})",
                self.entries.keys().collect::<Vec<_>>()
            ))
        })?;
        if t.shape.len() != D {
            return Err(DataError::Invalid(format!(
                "`{key}` has shape {:?}, asked for a rank-{D} tensor",
                t.shape
            )));
        }
        Ok(t)
    }

    /// A float entry as a rank-`D` tensor on `device`.
    pub fn float<const D: usize>(&self, key: &str, device: &Device) -> Result<Tensor<D>> {
        let t = self.entry::<D>(key)?;
        match &t.data {
            HostData::F32(v) => Ok(Tensor::from_data(
                TensorData::new(v.clone(), t.shape.clone()),
                device,
            )),
            _ => Err(DataError::Invalid(format!("`{key}` is not a float entry"))),
        }
    }

    /// Moves a float entry out of the batch into a rank-`D` tensor, without copying it on the host
    /// (the hot path of a training step; `float` keeps the batch whole).
    pub fn take_float<const D: usize>(&mut self, key: &str, device: &Device) -> Result<Tensor<D>> {
        self.entry::<D>(key)?;
        match self.entries.remove(key).map(|t| (t.shape, t.data)) {
            Some((shape, HostData::F32(v))) => {
                Ok(Tensor::from_data(TensorData::new(v, shape), device))
            }
            Some((shape, data)) => {
                self.entries
                    .insert(key.to_string(), HostTensor { shape, data });
                Err(DataError::Invalid(format!("`{key}` is not a float entry")))
            }
            None => Err(DataError::Invalid(format!("batch has no `{key}`"))),
        }
    }

    /// A bool entry (`*_is_pad`) as a rank-`D` tensor on `device`.
    pub fn bool<const D: usize>(&self, key: &str, device: &Device) -> Result<Tensor<D, Bool>> {
        let t = self.entry::<D>(key)?;
        match &t.data {
            HostData::Bool(v) => Ok(Tensor::from_data(
                TensorData::new(v.clone(), t.shape.clone()),
                device,
            )),
            _ => Err(DataError::Invalid(format!("`{key}` is not a bool entry"))),
        }
    }

    /// An integer entry (`index`, `episode_index`, ...) as a rank-`D` tensor on `device`.
    pub fn int<const D: usize>(&self, key: &str, device: &Device) -> Result<Tensor<D, Int>> {
        let t = self.entry::<D>(key)?;
        match &t.data {
            HostData::I64(v) => Ok(Tensor::from_data(
                TensorData::new(v.clone(), t.shape.clone()),
                device,
            )),
            _ => Err(DataError::Invalid(format!(
                "`{key}` is not an integer entry"
            ))),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoaderConfig {
    pub batch_size: usize,
    pub shuffle: bool,
    pub seed: u64,
    pub num_workers: usize,
    /// Batches each worker may have ready ahead of the consumer.
    pub prefetch: usize,
    pub drop_last: bool,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            batch_size: 8,
            shuffle: true,
            seed: 1000,
            num_workers: 2,
            prefetch: 2,
            drop_last: true,
        }
    }
}

/// The sample order of one epoch: `indices` shuffled with a ChaCha8 stream seeded by
/// (seed, epoch), so any epoch can be reproduced on resume.
pub fn epoch_order(indices: &[usize], seed: u64, epoch: u64, shuffle: bool) -> Vec<usize> {
    let mut order = indices.to_vec();
    if shuffle {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(epoch);
        order.shuffle(&mut rng);
    }
    order
}

/// Loads batches of `indices` (global frame indices, e.g. the frames of the training episodes).
pub struct BatchLoader {
    dataset: Arc<LeRobotDataset>,
    frames: Arc<dyn FrameSource + Send>,
    indices: Vec<usize>,
    chunk: ChunkConfig,
    pub config: LoaderConfig,
}

impl BatchLoader {
    pub fn new(
        dataset: Arc<LeRobotDataset>,
        frames: Arc<dyn FrameSource + Send>,
        indices: Vec<usize>,
        chunk: ChunkConfig,
        config: LoaderConfig,
    ) -> Result<Self> {
        if config.batch_size == 0 {
            return Err(DataError::Invalid("batch_size must be at least 1".into()));
        }
        if let Some(&bad) = indices.iter().find(|&&i| i >= dataset.num_frames()) {
            return Err(DataError::Invalid(format!(
                "sample index {bad} is past the dataset ({} frames)",
                dataset.num_frames()
            )));
        }
        Ok(Self {
            dataset,
            frames,
            indices,
            chunk,
            config,
        })
    }

    pub fn batches_per_epoch(&self) -> usize {
        let n = self.indices.len() / self.config.batch_size;
        if self.config.drop_last || self.indices.len().is_multiple_of(self.config.batch_size) {
            n
        } else {
            n + 1
        }
    }

    /// Iterates over the batches of `epoch`, starting at batch `skip` (for exact resume).
    pub fn epoch(&self, epoch: u64, skip: usize) -> EpochIter {
        let order = epoch_order(&self.indices, self.config.seed, epoch, self.config.shuffle);
        let bs = self.config.batch_size;
        let batches: Arc<Vec<Vec<usize>>> = Arc::new(
            order
                .chunks(bs)
                .take(self.batches_per_epoch())
                .skip(skip)
                .map(<[usize]>::to_vec)
                .collect(),
        );
        let workers = self.config.num_workers.max(1);
        let mut receivers = Vec::with_capacity(workers);
        let mut handles = Vec::with_capacity(workers);
        for w in 0..workers {
            let (tx, rx) = bounded(self.config.prefetch.max(1));
            receivers.push(rx);
            let (ds, fr, batches, chunk) = (
                self.dataset.clone(),
                self.frames.clone(),
                batches.clone(),
                self.chunk,
            );
            handles.push(std::thread::spawn(move || {
                for b in batches.iter().skip(w).step_by(workers) {
                    let built = b
                        .iter()
                        .map(|&i| build_sample(&ds, fr.as_ref(), i, &chunk))
                        .collect::<Result<Vec<_>>>()
                        .and_then(Batch::stack);
                    let failed = built.is_err();
                    if tx.send(built).is_err() || failed {
                        return;
                    }
                }
            }));
        }
        EpochIter {
            receivers,
            handles,
            next: 0,
            total: batches.len(),
        }
    }
}

pub struct EpochIter {
    receivers: Vec<Receiver<Result<Batch>>>,
    handles: Vec<JoinHandle<()>>,
    next: usize,
    total: usize,
}

impl Iterator for EpochIter {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total {
            return None;
        }
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        Some(
            rx.recv()
                .unwrap_or_else(|_| Err(DataError::Invalid("batch worker stopped".into()))),
        )
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.total - self.next;
        (n, Some(n))
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        // Dropping the receivers unblocks workers waiting to send; then they exit.
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
