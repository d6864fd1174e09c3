//! The fuzz targets' corpora, replayed on stable inside the workspace: the fuzz crate's bodies
//! and its replay test, compiled here (`tests/fuzz` is its own workspace, for cargo fuzz, and
//! building it apart would build every dependency a second time).

#[path = "../fuzz/src/lib.rs"]
#[allow(dead_code)]
mod bodies;
