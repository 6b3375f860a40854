//! Pins the exact ASCII PLY layout (what MeshLab/CloudCompare are given).

#![allow(clippy::unwrap_used)]

use bin_cloud::ply::{write_ply, PlyWriteOptions};
use bin_cloud::StructuredCloud;

#[test]
fn ascii_ply_with_segments() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scene.ply");
    let cloud = StructuredCloud::new(
        2,
        2,
        vec![[1.5, -2.0, 600.0], [0.0; 3], [3.0, 4.0, 610.25], [0.0; 3]],
    )
    .unwrap();
    let opts = PlyWriteOptions {
        ascii: true,
        ..Default::default()
    };
    write_ply(
        &path,
        &cloud,
        None,
        &[[0.0, 0.0, 500.0, 100.0, 0.0, 500.0]],
        &opts,
    )
    .unwrap();
    insta::assert_snapshot!(std::fs::read_to_string(&path).unwrap());
}
