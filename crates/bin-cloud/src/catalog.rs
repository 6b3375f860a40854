//! Bin facts: outer dimensions of the published bin models, the per-scene half-height table
//! the reference falls back on, and the reference's normalisation constants
//! (`fixtures/bin_catalog.json`).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::CloudError;
use crate::normalize::Normalization;

const BUILTIN_CATALOG: &str = include_str!("../../../fixtures/bin_catalog.json");

/// One bin model of the catalog.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinModelInfo {
    /// Id `NNN` of `bin_NNN.stl` / `bin_NNN.txt`.
    pub bin_model_id: u32,
    /// Outer length (local x extent) in mm.
    pub outer_length_mm: f64,
    /// Outer width (local y extent) in mm.
    pub outer_width_mm: f64,
    /// z of the top rim in the bin frame (half the height) in mm.
    pub top_z_mm: f64,
    /// Full outer height in mm.
    pub height_mm: f64,
    /// Rows of the model's line annotation.
    #[serde(default)]
    pub annotation_rows: usize,
}

/// Normalisation constants as the catalog stores them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CatalogNormalisation {
    /// Per-channel mean in mm.
    pub mean_mm: [f64; 3],
    /// Per-channel standard deviation in mm.
    pub std_mm: [f64; 3],
}

/// The bin catalog.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinCatalog {
    /// Bin models, by id.
    pub bin_models: Vec<BinModelInfo>,
    /// Half of the bin height (mm) per scene folder name, used when an entry has no
    /// `bin_height` (the reference's `get_bin_z_offset`).
    pub scene_half_height_mm: BTreeMap<String, f64>,
    /// The reference's input normalisation.
    pub reference_normalisation: CatalogNormalisation,
}

impl BinCatalog {
    /// The catalog compiled into the crate (`fixtures/bin_catalog.json`).
    pub fn builtin() -> Result<Self, CloudError> {
        serde_json::from_str(BUILTIN_CATALOG)
            .map_err(|e| CloudError::format("fixtures/bin_catalog.json (built in)", e.to_string()))
    }

    /// Reads a catalog file of the same shape.
    pub fn from_path(path: &Path) -> Result<Self, CloudError> {
        let text = std::fs::read_to_string(path).map_err(|e| CloudError::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| CloudError::format(path, e.to_string()))
    }

    /// The model with this id.
    pub fn bin_model(&self, id: u32) -> Option<&BinModelInfo> {
        self.bin_models.iter().find(|m| m.bin_model_id == id)
    }

    /// Full bin height (mm) of a scene from the half-height table.
    pub fn scene_bin_height_mm(&self, scene: &str) -> Option<f64> {
        self.scene_half_height_mm.get(scene).map(|h| 2.0 * h)
    }

    /// The reference normalisation as a [`Normalization`].
    pub fn normalization(&self) -> Result<Normalization, CloudError> {
        Normalization::new(
            self.reference_normalisation.mean_mm,
            self.reference_normalisation.std_mm,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_catalog_matches_the_preset_and_the_table() {
        let c = BinCatalog::builtin().unwrap();
        assert_eq!(c.bin_models.len(), 11);
        assert_eq!(c.normalization().unwrap(), Normalization::reference());
        assert_eq!(c.scene_bin_height_mm("TestCarton"), Some(96.0));
        assert_eq!(c.bin_model(5).unwrap().height_mm, 217.5);
        assert!(c.scene_bin_height_mm("NoSuchScene").is_none());
        for m in &c.bin_models {
            assert!((2.0 * m.top_z_mm - m.height_mm).abs() < 1e-9);
        }
    }
}
