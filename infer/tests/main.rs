//! act-infer's integration tests, one binary: each file beside this one is a module, so burn
//! and arrow are linked once, not once per file.

mod blend;
mod cli;
mod lerobot_runtime;
mod serve;
mod wgpu;
