//! act-eval's integration tests, one binary: each file beside this one is a module, so burn
//! and arrow are linked once, not once per file.

mod end_to_end;
mod remote_rollout;
mod sim;
mod vision_job;
