//! The published bin dataset: `dataset.json`, line annotations, bin models and samples.

mod json;
mod lines_txt;

pub use json::{
    read_dataset_json, write_dataset_json, DatasetEntry, DatasetFile, DatasetJson, Matrix4,
};
pub use lines_txt::{format_numpy_e18, parse_float_table, read_lines_txt, write_lines_txt};
