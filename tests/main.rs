//! The workspace's integration tests, one binary: each file beside this one is a module, so
//! burn and arrow are linked once, not once per file.

mod audit_repair_import;
mod bad_input;
mod common;
mod lerobot_interop;
mod stats_parity;
mod writer_cache_batch;
