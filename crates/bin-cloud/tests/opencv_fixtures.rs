//! EXR files written by OpenCV (`fixtures/bin-cloud/make_exr_fixtures.py`) load to exactly the
//! values OpenCV reads back, and resizing picks the same source pixels as
//! `cv2.resize(..., interpolation=cv2.INTER_NEAREST_EXACT)`.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use bin_cloud::exr::SampleType;
use bin_cloud::resize::{nearest_exact_indices, resize_nearest_exact};
use bin_cloud::{read_exr, ChannelLayout, StructuredCloud};
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/bin-cloud")
        .join(name)
}

fn load_json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

#[test]
fn opencv_exrs_load_to_exact_values() {
    let expected = load_json("exr_expected.json");
    let files = expected["files"].as_object().unwrap();
    assert_eq!(files.len(), 4);
    for (name, want) in files {
        let loaded = read_exr(&fixture(name)).unwrap();
        let cloud = &loaded.cloud;
        assert_eq!(loaded.channels, ChannelLayout::Bgr, "{name}");
        assert_eq!(cloud.width() as u64, want["width"].as_u64().unwrap());
        assert_eq!(cloud.height() as u64, want["height"].as_u64().unwrap());
        assert_eq!(
            loaded.non_finite_points as u64,
            want["non_finite_points"].as_u64().unwrap(),
            "{name}"
        );
        let want_sample = if name.contains("f16") {
            SampleType::F16
        } else {
            SampleType::F32
        };
        assert_eq!(loaded.sample, want_sample, "{name}");
        let rows = want["xyz"].as_array().unwrap();
        let mut checked = 0;
        for (r, row) in rows.iter().enumerate() {
            for (c, p) in row.as_array().unwrap().iter().enumerate() {
                let got = cloud.get(r, c).unwrap();
                let coords: Vec<Option<f64>> =
                    p.as_array().unwrap().iter().map(Value::as_f64).collect();
                if coords.iter().any(Option::is_none) {
                    assert_eq!(got, [0.0; 3], "{name} ({r}, {c}) was non-finite");
                } else {
                    for k in 0..3 {
                        let w = coords[k].unwrap() as f32;
                        assert_eq!(got[k].to_bits(), w.to_bits(), "{name} ({r}, {c})[{k}]");
                    }
                }
                checked += 1;
            }
        }
        assert_eq!(checked, cloud.len());
    }
    // Spot checks that pin the channel mapping (X in "B", Z in "R").
    let zip = read_exr(&fixture("opencv_f32_zip.exr")).unwrap().cloud;
    let p = zip.get(30, 20).unwrap();
    assert!(p[2] > 500.0 && p[0] > 20.0 && p[1] < -20.0, "{p:?}");
    assert_eq!(zip.get(3, 4).unwrap(), [0.0; 3]);
}

#[test]
fn resize_matches_opencv_inter_nearest_exact() {
    let expected = load_json("resize_expected.json");
    let cases = expected["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    for case in cases {
        let get = |k: &str| case[k].as_u64().unwrap() as usize;
        let (sw, sh, dw, dh) = (
            get("src_width"),
            get("src_height"),
            get("dst_width"),
            get("dst_height"),
        );
        let want_col: Vec<usize> = case["src_col"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let want_row: Vec<usize> = case["src_row"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(nearest_exact_indices(sw, dw), want_col, "{sw} -> {dw}");
        assert_eq!(nearest_exact_indices(sh, dh), want_row, "{sh} -> {dh}");

        // The whole-image resize picks the same pixels.
        let pts: Vec<[f32; 3]> = (0..sh)
            .flat_map(|r| (0..sw).map(move |c| [c as f32, r as f32, 1.0]))
            .collect();
        let src = StructuredCloud::new(sw, sh, pts).unwrap();
        let out = resize_nearest_exact(&src, dw, dh).unwrap();
        for (r, &wr) in want_row.iter().enumerate() {
            for (c, &wc) in want_col.iter().enumerate() {
                assert_eq!(out.get(r, c).unwrap(), [wc as f32, wr as f32, 1.0]);
            }
        }
    }
}

#[test]
fn naive_rounding_differs_from_the_opencv_rule_somewhere() {
    // The reason the exact rule matters: floor((i + 0.5) * S / D) is not what OpenCV does.
    let expected = load_json("resize_expected.json");
    let mut differs = false;
    for case in expected["cases"].as_array().unwrap() {
        for (src_key, dst_key, map_key) in [
            ("src_width", "dst_width", "src_col"),
            ("src_height", "dst_height", "src_row"),
        ] {
            let s = case[src_key].as_u64().unwrap() as usize;
            let d = case[dst_key].as_u64().unwrap() as usize;
            let want = case[map_key].as_array().unwrap();
            for (i, w) in want.iter().enumerate() {
                let naive = (((i as f64 + 0.5) * s as f64 / d as f64).floor() as usize).min(s - 1);
                differs |= naive as u64 != w.as_u64().unwrap();
            }
        }
    }
    assert!(
        differs,
        "expected the naive rule to differ at one of the fixture sizes (2 -> 5)"
    );
}
