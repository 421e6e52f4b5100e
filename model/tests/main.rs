//! act-model's integration tests, one binary: each file beside this one is a module, so burn
//! and arrow are linked once, not once per file.

mod dropout_seed;
mod lerobot_parity;
