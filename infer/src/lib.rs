//! act-infer: the policy runtime (action queue, temporal ensembling) and `act-infer bench`.
//!
//! Not built yet: this crate is filled in by the inference issue (#6).
