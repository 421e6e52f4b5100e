//! Workspace integration tests live beside this file (tests/*.rs); this library only anchors the
//! root package that owns them.
