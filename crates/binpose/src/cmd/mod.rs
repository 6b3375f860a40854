//! One module per subcommand.

pub mod convert;
pub mod detect_raw;
pub mod info;
pub mod pose;
pub mod predict;
