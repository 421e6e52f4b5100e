//! act-eval: MuJoCo ALOHA evaluation through a simulator subprocess (evals/sim/).
//!
//! Not built yet: this crate is filled in by the evaluation issue (#7).
