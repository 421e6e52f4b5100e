//! Seeded mutations of real inputs, for the robustness tests of every parser a user or a network
//! feeds (datasets, TFRecord, bags, `.npz`, checkpoints, frames, recipes) and for
//! `cargo run -p act-data --example fuzz`. The same seed gives the same mutations.

/// A deterministic source of mutations (a 64-bit LCG: fast, reproducible, no dependency).
pub struct Mutator(u64);

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator(seed ^ 0x9e37_79b9_7f4a_7c15)
    }

    /// A number in `0..n` (0 when n is 0).
    pub fn below(&mut self, n: usize) -> usize {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 33) as usize) % n.max(1)
    }

    /// `input` changed in one of the ways corrupt or hostile files are: bits flipped, a byte
    /// overwritten, a length inflated to `0xFFFFFFFF`, truncated, a stretch deleted or repeated.
    pub fn mutate(&mut self, input: &[u8]) -> Vec<u8> {
        let mut b = input.to_vec();
        if b.is_empty() {
            return b;
        }
        let n = b.len();
        match self.below(6) {
            0 => {
                for _ in 0..1 + self.below(8) {
                    let i = self.below(n);
                    b[i] ^= 1 << self.below(8);
                }
            }
            1 => {
                let i = self.below(n);
                b[i] = self.below(256) as u8;
            }
            2 if n >= 4 => {
                let i = self.below(n - 3);
                b[i..i + 4].copy_from_slice(&[0xff; 4]);
            }
            3 => b.truncate(self.below(n)),
            4 => {
                let i = self.below(n);
                let len = self.below((n - i).min(64)) + 1;
                b.drain(i..i + len);
            }
            _ => {
                let i = self.below(n);
                let len = self.below((n - i).min(64)) + 1;
                let copy = b[i..i + len].to_vec();
                b.splice(i..i, copy);
            }
        }
        b
    }
}

pub use crate::error::no_panic;

/// Runs a parser on a mutated input: `Ok(true)` when it refused the input with an error,
/// `Ok(false)` when it read it, `Err` with the message when it panicked.
pub fn refused<T, E>(f: impl FnOnce() -> Result<T, E>) -> Result<bool, String> {
    no_panic(f).map(|r| r.is_err())
}
