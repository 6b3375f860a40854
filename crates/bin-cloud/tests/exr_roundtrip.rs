//! EXR write/read round trips, determinism and hostile headers.

#![allow(clippy::unwrap_used)]

use bin_cloud::exr::SampleType;
use bin_cloud::StructuredCloud;
use bin_cloud::{read_exr, write_exr, ChannelLayout, CloudError, ExrCompression, ExrWriteOptions};

fn sample_cloud(width: usize, height: usize) -> StructuredCloud {
    let mut pts = Vec::with_capacity(width * height);
    for r in 0..height {
        for c in 0..width {
            if (r + c) % 7 == 0 {
                pts.push([0.0; 3]);
            } else {
                pts.push([
                    c as f32 * 1.25 - 40.0,
                    r as f32 * -0.75 + 3.5,
                    600.0 + (r * c) as f32 * 0.125,
                ]);
            }
        }
    }
    StructuredCloud::new(width, height, pts).unwrap()
}

#[test]
fn lossless_round_trips_for_every_lossless_compression_and_layout() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(37, 21);
    for compression in [
        ExrCompression::None,
        ExrCompression::Rle,
        ExrCompression::Zip1,
        ExrCompression::Zip16,
        ExrCompression::Piz,
    ] {
        for channels in [ChannelLayout::Bgr, ChannelLayout::Xyz] {
            let path = dir.path().join(format!("{compression:?}_{channels:?}.exr"));
            let opts = ExrWriteOptions {
                channels,
                sample: SampleType::F32,
                compression,
            };
            write_exr(&path, &cloud, &opts).unwrap();
            let loaded = read_exr(&path).unwrap();
            assert_eq!(loaded.cloud, cloud, "{compression:?} {channels:?}");
            assert_eq!(loaded.channels, channels);
            assert_eq!(loaded.non_finite_points, 0);
            assert_eq!(loaded.sample, SampleType::F32);
        }
    }
}

#[test]
fn half_float_round_trip_is_within_f16_precision() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(16, 9);
    let path = dir.path().join("half.exr");
    let opts = ExrWriteOptions {
        sample: SampleType::F16,
        ..Default::default()
    };
    write_exr(&path, &cloud, &opts).unwrap();
    let loaded = read_exr(&path).unwrap();
    assert_eq!(loaded.sample, SampleType::F16);
    for (a, b) in loaded.cloud.points().iter().zip(cloud.points()) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= b[k].abs() * 1e-3, "{a:?} vs {b:?}");
        }
    }
    // Zeros stay exactly zero.
    assert_eq!(loaded.cloud.valid_count(), cloud.valid_count());
}

#[test]
fn writing_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(300, 70);
    let a = dir.path().join("a.exr");
    let b = dir.path().join("b.exr");
    write_exr(&a, &cloud, &ExrWriteOptions::default()).unwrap();
    write_exr(&b, &cloud, &ExrWriteOptions::default()).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn non_finite_points_are_zeroed_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let mut cloud = sample_cloud(5, 4);
    cloud.points_mut()[3] = [f32::NAN, 1.0, 2.0];
    cloud.points_mut()[7] = [1.0, f32::INFINITY, 2.0];
    let path = dir.path().join("nan.exr");
    write_exr(&path, &cloud, &ExrWriteOptions::default()).unwrap();
    let loaded = read_exr(&path).unwrap();
    assert_eq!(loaded.non_finite_points, 2);
    assert_eq!(loaded.cloud.points()[3], [0.0; 3]);
    assert_eq!(loaded.cloud.points()[7], [0.0; 3]);
    assert_eq!(loaded.cloud.points()[8], cloud.points()[8]);
}

#[test]
fn other_channel_sets_are_refused_with_their_names() {
    use exr::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rgba.exr");
    let img = Image::from_channels(
        (4, 3),
        SpecificChannels::rgba(|_pos: Vec2<usize>| (0.5f32, 0.5f32, 0.5f32, 1.0f32)),
    );
    img.write().to_file(&path).unwrap();
    let err = read_exr(&path).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, CloudError::Channels { .. }), "{msg}");
    assert!(
        msg.contains("A, B, G, R") && msg.contains("rgba.exr"),
        "{msg}"
    );
}

#[test]
fn missing_and_garbage_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.exr");
    assert!(matches!(read_exr(&missing), Err(CloudError::Io { .. })));
    let garbage = dir.path().join("garbage.exr");
    std::fs::write(&garbage, b"definitely not an exr file").unwrap();
    let msg = read_exr(&garbage).unwrap_err().to_string();
    assert!(msg.contains("garbage.exr"), "{msg}");
}

/// Patches the `dataWindow` attribute of a written file to claim a huge image: the reader must
/// refuse before allocating.
#[test]
fn absurd_header_size_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.exr");
    write_exr(&path, &sample_cloud(4, 4), &ExrWriteOptions::default()).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let key = b"dataWindow\0box2i\0";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len() + 4;
    let huge: i32 = 999_999;
    bytes[at + 8..at + 12].copy_from_slice(&huge.to_le_bytes());
    bytes[at + 12..at + 16].copy_from_slice(&huge.to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let err = read_exr(&path).unwrap_err();
    assert!(err.to_string().contains("huge.exr"), "{err}");
}

#[test]
fn empty_cloud_cannot_be_written() {
    let dir = tempfile::tempdir().unwrap();
    let err = write_exr(
        &dir.path().join("e.exr"),
        &StructuredCloud::zeros(0, 0),
        &ExrWriteOptions::default(),
    );
    assert!(matches!(err, Err(CloudError::InvalidArgument(_))));
}

#[test]
fn lossy_compressions_round_trip_within_their_precision() {
    let dir = tempfile::tempdir().unwrap();
    // Smooth and without missing points: B44 quantises 4x4 blocks relative to their range.
    let pts = (0..33 * 20)
        .map(|i| {
            [
                (i % 33) as f32 * 2.0 - 30.0,
                (i / 33) as f32 * 1.5 - 15.0,
                800.0 + (i % 33) as f32 * 0.5,
            ]
        })
        .collect();
    let cloud = StructuredCloud::new(33, 20, pts).unwrap();
    for (compression, sample, rel, abs) in [
        (ExrCompression::Pxr24, SampleType::F32, 1e-4f32, 0.0f32),
        (ExrCompression::B44, SampleType::F16, 1e-2, 4.0),
        (ExrCompression::B44a, SampleType::F16, 1e-2, 4.0),
        // B44 leaves f32 channels uncompressed: exact.
        (ExrCompression::B44, SampleType::F32, 0.0, 0.0),
    ] {
        let path = dir.path().join(format!("{compression:?}_{sample:?}.exr"));
        let opts = ExrWriteOptions {
            channels: ChannelLayout::Xyz,
            sample,
            compression,
        };
        write_exr(&path, &cloud, &opts).unwrap();
        let loaded = read_exr(&path).unwrap();
        assert_eq!(loaded.sample, sample);
        for (a, b) in loaded.cloud.points().iter().zip(cloud.points()) {
            for k in 0..3 {
                let tol = rel * b[k].abs() + abs;
                assert!(
                    (a[k] - b[k]).abs() <= tol,
                    "{compression:?} {sample:?}: {a:?} vs {b:?}"
                );
            }
        }
    }
}

/// A 24-row file of one chunk per row (no compression), and where its offset table is.
fn one_row_chunks(dir: &std::path::Path) -> (std::path::PathBuf, Vec<u8>, usize, usize) {
    let path = dir.join("rows.exr");
    let opts = ExrWriteOptions {
        compression: ExrCompression::None,
        ..Default::default()
    };
    write_exr(&path, &sample_cloud(16, 24), &opts).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let count = 24;
    // The table is followed by the first chunk: its first entry points right behind it.
    let table = (0..bytes.len() - 8)
        .find(|&p| {
            u64::from_le_bytes(bytes[p..p + 8].try_into().unwrap()) as usize == p + 8 * count
        })
        .unwrap();
    (path, bytes, table, count)
}

fn offset(bytes: &[u8], table: usize, i: usize) -> usize {
    u64::from_le_bytes(bytes[table + 8 * i..table + 8 * i + 8].try_into().unwrap()) as usize
}

fn format_error(path: &std::path::Path) -> String {
    match read_exr(path) {
        Err(e @ CloudError::Format { .. }) => e.to_string(),
        Err(e) => panic!("expected a format error, got {e}"),
        Ok(_) => panic!("a corrupt chunk table must not read"),
    }
}

/// A chunk table pointing every entry at the first chunk decodes (without the check) into an
/// image whose rows 1..24 are zeros; it is refused.
#[test]
fn chunk_table_pointing_at_one_chunk_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, mut bytes, table, count) = one_row_chunks(dir.path());
    assert!(read_exr(&path).is_ok());
    let first = offset(&bytes, table, 0) as u64;
    for i in 1..count {
        bytes[table + 8 * i..table + 8 * i + 8].copy_from_slice(&first.to_le_bytes());
    }
    std::fs::write(&path, &bytes).unwrap();
    let msg = format_error(&path);
    assert!(msg.contains("chunk"), "{msg}");
}

/// Chunks that all claim row 0 (the table itself intact) are refused.
#[test]
fn chunks_claiming_the_same_rows_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, mut bytes, table, count) = one_row_chunks(dir.path());
    for i in 0..count {
        let at = offset(&bytes, table, i);
        bytes[at..at + 4].copy_from_slice(&0i32.to_le_bytes());
    }
    std::fs::write(&path, &bytes).unwrap();
    let msg = format_error(&path);
    assert!(msg.contains("same block"), "{msg}");

    // A chunk off the layer's rows.
    let (path, mut bytes, table, _) = one_row_chunks(dir.path());
    let at = offset(&bytes, table, 5);
    bytes[at..at + 4].copy_from_slice(&1000i32.to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let msg = format_error(&path);
    assert!(msg.contains("row 1000"), "{msg}");
}

/// A small header in front of a large (sparse) file is refused from the header and the file's
/// length, before the file is read.
#[test]
fn file_far_larger_than_its_header_says_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _, _) = one_row_chunks(dir.path());
    let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(3 << 30).unwrap();
    drop(f);
    let msg = format_error(&path);
    assert!(
        msg.contains("more than an EXR of its header's size"),
        "{msg}"
    );
}

/// A file of two layers: `first` (its channels, each sample `value`) and then the scan in
/// channels `B`, `G`, `R`.
fn two_layer_file(path: &std::path::Path, cloud: &StructuredCloud, first: &[&str], value: f32) {
    use exr::prelude::*;
    let (w, h) = (cloud.width(), cloud.height());
    let n = w * h;
    let other: SmallVec<[AnyChannel<FlatSamples>; 4]> = first
        .iter()
        .map(|name| AnyChannel::new(*name, FlatSamples::F32(vec![value; n])))
        .collect();
    let axis = |a: usize| FlatSamples::F32(cloud.points().iter().map(|p| p[a]).collect());
    let scan: SmallVec<[AnyChannel<FlatSamples>; 4]> = (0..3)
        .map(|a| AnyChannel::new(["B", "G", "R"][a], axis(a)))
        .collect();
    let layer = |name: &str, channels| {
        Layer::new(
            (w, h),
            LayerAttributes::named(name),
            Encoding::FAST_LOSSLESS,
            AnyChannels::sort(channels),
        )
    };
    let image = Image::from_layers(
        ImageAttributes::new(IntegerBounds::from_dimensions((w, h))),
        [layer("other", other), layer("scan", scan)]
            .into_iter()
            .collect::<Layers<_>>(),
    );
    image.write().to_file(path).unwrap();
}

#[test]
fn the_scan_layer_is_read_when_an_earlier_layer_holds_its_channels_among_others() {
    // The first layer holds B, G, R and A: not a scan (four channels). The decoder's first
    // layer with B, G, R is that one; the scan is the second.
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(19, 11);
    let path = dir.path().join("two_layers.exr");
    two_layer_file(&path, &cloud, &["A", "B", "G", "R"], 7.0);
    let loaded = read_exr(&path).unwrap();
    assert_eq!(loaded.cloud, cloud);
    assert_eq!(loaded.channels, ChannelLayout::Bgr);
}

#[test]
fn the_scan_layer_is_read_after_a_layer_of_other_channels() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(19, 11);
    let path = dir.path().join("other_then_scan.exr");
    two_layer_file(&path, &cloud, &["depth"], 7.0);
    let loaded = read_exr(&path).unwrap();
    assert_eq!(loaded.cloud, cloud);
}
