//! act-train's integration tests, one binary: each file beside this one is a module, so burn
//! and arrow are linked once, not once per file.

mod normalization;
mod recipes;
mod training;
mod wgpu;
