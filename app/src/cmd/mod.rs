//! One module per subcommand, plus the arguments they share.

pub mod bench;
pub mod bench_composite;
pub mod bench_load;
pub mod bench_net;
pub mod bench_peer;
pub mod bench_render;
pub mod common;
pub mod demo;
pub mod eval;
pub mod eval_latency;
pub mod eval_render;
pub mod render;
pub mod resources;
pub mod serve;
