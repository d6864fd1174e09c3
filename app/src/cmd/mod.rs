//! One module per subcommand, plus the arguments they share.

pub mod common;
pub mod render;
