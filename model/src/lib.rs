//! act-model: the ACT network (ResNet-18 backbone, DETR-style transformer, CVAE encoder), its loss and
//! LeRobot-named weight I/O, built on burn 0.22.
//!
//! Not built yet: this crate is filled in by the model issue (#4). It exists now so the workspace has
//! the layout of DESIGN.md and burn is compiled once, with the features every crate shares.
