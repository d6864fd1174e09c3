//! The workspace's integration tests, one module per file (see Cargo.toml for the two that run
//! in binaries of their own). Run one file's tests with its module path as the filter:
//! `cargo test --release -p voxwarp-tests --test integration gpu_backend::`.

mod bricks;
mod catalog;
mod cpu_backend;
mod deferred;
mod dicom;
mod fuzz_replay;
mod gpu_backend;
mod gpu_reprojector;
mod layers;
mod loaders;
mod near_plane;
mod ray_casting;
mod reprojector;
mod series;
mod sortlast;
mod two_frame;
mod warp_stability;
