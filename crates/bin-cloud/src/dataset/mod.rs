//! The published bin dataset: `dataset.json` (both layouts), line annotations, bin models,
//! ground truth and scene-level splits. See `docs/bin-cloud.md` and the dataset layout doc.

mod json;
mod lines_txt;
mod loader;
pub mod old_layout;
mod split;
pub mod transform;

pub use json::{
    read_dataset_json, write_dataset_json, DatasetEntry, DatasetFile, DatasetJson, Matrix4,
};
pub use lines_txt::{format_numpy_e18, parse_float_table, read_lines_txt, write_lines_txt};
pub use loader::{BinHeightSource, Dataset, Layout, Sample, SampleInfo, Split};
pub use split::{scenes, shared_scenes, split_by_scene, SceneSplit};
