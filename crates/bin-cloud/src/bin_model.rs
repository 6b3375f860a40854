//! Bin meshes (`bin_models/bin_NNN.stl`): outer dimensions from the bounding box.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::CloudError;

/// Largest STL accepted (bytes); the published bin meshes are a few MB.
pub const MAX_STL_BYTES: u64 = 1 << 30;

/// Axis-aligned bounding box of a bin mesh in its local frame (origin at the centre, z up out
/// of the opening, x along the longer side).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinDimensions {
    /// Minimum corner `[x, y, z]` mm.
    pub min_mm: [f64; 3],
    /// Maximum corner `[x, y, z]` mm.
    pub max_mm: [f64; 3],
    /// Number of triangles read.
    pub triangles: usize,
}

impl BinDimensions {
    /// Outer length: x extent, mm.
    pub fn length_mm(&self) -> f64 {
        self.max_mm[0] - self.min_mm[0]
    }

    /// Outer width: y extent, mm.
    pub fn width_mm(&self) -> f64 {
        self.max_mm[1] - self.min_mm[1]
    }

    /// Outer height: z extent, mm.
    pub fn height_mm(&self) -> f64 {
        self.max_mm[2] - self.min_mm[2]
    }
}

/// Reads an STL (ASCII or binary) and returns its bounding box. Triangles are streamed, so a
/// header claiming billions of triangles costs nothing before the data runs out.
pub fn read_bin_dimensions(path: &Path) -> Result<BinDimensions, CloudError> {
    let meta = std::fs::metadata(path).map_err(|e| CloudError::io(path, e))?;
    if meta.len() > MAX_STL_BYTES {
        return Err(CloudError::format(
            path,
            format!(
                "STL of {} bytes exceeds the limit of {MAX_STL_BYTES}",
                meta.len()
            ),
        ));
    }
    let mut f = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let reader = stl_io::create_stl_reader(&mut f)
        .map_err(|e| CloudError::format(path, format!("not a readable STL: {e}")))?;
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    let mut triangles = 0usize;
    for (i, t) in reader.enumerate() {
        let t = t.map_err(|e| CloudError::format(path, format!("STL triangle {i}: {e}")))?;
        for v in &t.vertices {
            for k in 0..3 {
                let c = f64::from(v.0[k]);
                if !c.is_finite() {
                    return Err(CloudError::format(
                        path,
                        format!("STL triangle {i} has a non-finite vertex"),
                    ));
                }
                min[k] = min[k].min(c);
                max[k] = max[k].max(c);
            }
        }
        triangles += 1;
    }
    if triangles == 0 {
        return Err(CloudError::format(path, "STL has no triangles"));
    }
    Ok(BinDimensions {
        min_mm: min,
        max_mm: max,
        triangles,
    })
}

/// Writes a closed box mesh `[-l/2, l/2] x [-w/2, w/2] x [-h/2, h/2]` (12 triangles) as binary
/// STL: a stand-in bin model for tests and synthetic data.
pub fn write_box_stl(
    path: &Path,
    length_mm: f32,
    width_mm: f32,
    height_mm: f32,
) -> Result<(), CloudError> {
    use stl_io::{Normal, Triangle, Vertex};
    let (x, y, z) = (length_mm / 2.0, width_mm / 2.0, height_mm / 2.0);
    let c = |i: u8| {
        Vertex::new([
            if i & 1 == 0 { -x } else { x },
            if i & 2 == 0 { -y } else { y },
            if i & 4 == 0 { -z } else { z },
        ])
    };
    let quads: [([u8; 4], [f32; 3]); 6] = [
        ([0, 2, 3, 1], [0.0, 0.0, -1.0]),
        ([4, 5, 7, 6], [0.0, 0.0, 1.0]),
        ([0, 1, 5, 4], [0.0, -1.0, 0.0]),
        ([2, 6, 7, 3], [0.0, 1.0, 0.0]),
        ([0, 4, 6, 2], [-1.0, 0.0, 0.0]),
        ([1, 3, 7, 5], [1.0, 0.0, 0.0]),
    ];
    let mut tris = Vec::with_capacity(12);
    for (q, n) in quads {
        let normal = Normal::new(n);
        tris.push(Triangle {
            normal,
            vertices: [c(q[0]), c(q[1]), c(q[2])],
        });
        tris.push(Triangle {
            normal,
            vertices: [c(q[0]), c(q[2]), c(q[3])],
        });
    }
    let mut f = std::fs::File::create(path).map_err(|e| CloudError::io(path, e))?;
    stl_io::write_stl(&mut f, tris.iter()).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_dimensions_round_trip_and_truncation_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bin_000.stl");
        write_box_stl(&p, 599.57, 400.0, 135.625).unwrap();
        let d = read_bin_dimensions(&p).unwrap();
        assert_eq!(d.triangles, 12);
        assert!((d.length_mm() - 599.57).abs() < 1e-3);
        assert!((d.width_mm() - 400.0).abs() < 1e-9);
        assert!((d.height_mm() - 135.625).abs() < 1e-9);
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 20]).unwrap();
        let e = read_bin_dimensions(&p).unwrap_err().to_string();
        assert!(e.contains("bin_000.stl"), "{e}");
        // A binary header claiming 4 billion triangles with no data.
        let mut hostile = vec![0u8; 80];
        hostile.extend_from_slice(&u32::MAX.to_le_bytes());
        std::fs::write(&p, &hostile).unwrap();
        assert!(read_bin_dimensions(&p).is_err());
    }
}
