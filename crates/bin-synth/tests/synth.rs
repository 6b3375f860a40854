#![allow(clippy::unwrap_used)]
//! Integration tests of the generator: ground truth against the rendered points, sensor
//! statistics, skipping, determinism, the on-disk layout through `bin-cloud`, streaming.

use bin_cloud::{Dataset, Split};
use bin_synth::bin_model::BinModel;
use bin_synth::dataset::{plan_scenes, render_planned, LINES_DIR_NAME};
use bin_synth::generator::{render_with_camera, sample_scene};
use bin_synth::render::{look_at, PreparedView};
use bin_synth::stream::StreamMode;
use bin_synth::{
    render_view, write_dataset, DatasetSpec, Intrinsics, PixelGrid, Scene, SceneConfig,
    SensorConfig, SensorParams, StreamConfig, SynthConfig, SynthSample, SynthStream,
};
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rand::SeedableRng;

fn small_config(w: u32, h: u32) -> SynthConfig {
    SynthConfig::for_size(w, h)
}

fn samples(cfg: &SynthConfig, n: usize, seed: u64) -> Vec<SynthSample> {
    let grid = PixelGrid::full(&cfg.intrinsics);
    (0..200u64)
        .filter_map(|i| {
            let scene = sample_scene(cfg, seed * 1000 + i, 11, None);
            render_view(&scene, cfg, &grid, seed * 7919 + i, false).unwrap()
        })
        .take(n)
        .collect()
}

/// Fraction of points sampled along the segments whose pixel (or a 4-neighbour) holds a valid
/// point within `tol_mm` of the segment point's depth.
fn edge_support(s: &SynthSample, intr: &Intrinsics, segs: &[[f64; 6]], tol_mm: f32) -> f64 {
    let (w, h) = (s.cloud.width() as i64, s.cloud.height() as i64);
    let pts = s.cloud.points();
    let (mut hit, mut total) = (0usize, 0usize);
    for seg in segs {
        for k in 0..50 {
            let t = (k as f64 + 0.5) / 50.0;
            let p = [
                seg[0] + t * (seg[3] - seg[0]),
                seg[1] + t * (seg[4] - seg[1]),
                seg[2] + t * (seg[5] - seg[2]),
            ];
            let Some(uv) = intr.project(p) else { continue };
            let (u, v) = (uv[0].round() as i64, uv[1].round() as i64);
            if u < 0 || v < 0 || u >= w || v >= h {
                continue;
            }
            total += 1;
            let ok = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
                .iter()
                .any(|(du, dv)| {
                    let (x, y) = (u + du, v + dv);
                    x >= 0
                        && y >= 0
                        && x < w
                        && y < h
                        && pts[(y * w + x) as usize][2] > 0.0
                        && (pts[(y * w + x) as usize][2] - p[2] as f32).abs() < tol_mm
                });
            hit += ok as usize;
        }
    }
    hit as f64 / total.max(1) as f64
}

#[test]
fn ground_truth_edges_land_on_rim_pixels_at_matching_depth() {
    let cfg = small_config(258, 193);
    let ss = samples(&cfg, 8, 1);
    assert_eq!(ss.len(), 8);
    let (mut on, mut off) = (0.0, 0.0);
    for s in &ss {
        on += edge_support(s, &cfg.intrinsics, &s.truth.segments_camera_mm, 12.0);
        // The same edges moved 80 mm sideways in the camera frame: chance level.
        let moved: Vec<[f64; 6]> = s
            .truth
            .segments_camera_mm
            .iter()
            .map(|r| {
                [
                    r[0] + 80.0,
                    r[1] + 50.0,
                    r[2],
                    r[3] + 80.0,
                    r[4] + 50.0,
                    r[5],
                ]
            })
            .collect();
        off += edge_support(s, &cfg.intrinsics, &moved, 12.0);
    }
    let (on, off) = (on / ss.len() as f64, off / ss.len() as f64);
    eprintln!("edge support: ground truth {on:.3}, shifted {off:.3}");
    assert!(on > 0.6, "edge support {on}");
    assert!(on > 2.5 * off, "edge support {on} vs shifted {off}");
}

#[test]
fn transforms_are_canonical_rigid_motions() {
    let cfg = small_config(64, 48);
    for s in samples(&cfg, 20, 2) {
        let t = s.truth.transform_bin_to_camera;
        assert!(t[0][1] >= 0.0);
        let r = Matrix3::from_fn(|i, j| t[i][j]);
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-9);
        assert_eq!(t[3], [0.0, 0.0, 0.0, 1.0]);
        // Segments are the local edges moved by the transform.
        let l = s.truth.bin_dims_mm;
        let e0 = s.truth.segments_camera_mm[0];
        let len =
            ((e0[3] - e0[0]).powi(2) + (e0[4] - e0[1]).powi(2) + (e0[5] - e0[2]).powi(2)).sqrt();
        assert!((len - l[0]).abs() < 1e-6);
        assert!(s.truth.rim_in_view_fraction >= 0.85);
    }
}

#[test]
fn never_nan_and_missing_points_are_exact_zeros() {
    let cfg = StreamConfig {
        synth: small_config(128, 96),
        output_width: 64,
        output_height: 48,
        mode: StreamMode::LoaderPixels,
    };
    let stream = SynthStream::new(cfg, 3).unwrap();
    for s in stream.take(20) {
        let s = s.unwrap();
        assert_eq!((s.cloud.width(), s.cloud.height()), (64, 48));
        for p in s.cloud.points() {
            assert!(p.iter().all(|v| v.is_finite()));
            assert!(*p == [0.0; 3] || p[2] > 0.0, "{p:?}");
        }
        assert!(s.cloud.valid_count() > 0);
    }
}

#[test]
fn sensor_parameters_stay_in_their_ranges() {
    let cfg = small_config(64, 48);
    let sc = SensorConfig::default();
    for s in samples(&cfg, 30, 4) {
        let p = &s.sensor;
        assert!(
            (sc.noise_at_working_range_mm.0..=sc.noise_at_working_range_mm.1)
                .contains(&p.noise_at_working_range_mm)
        );
        assert!((sc.grazing_limit_deg.0..=sc.grazing_limit_deg.1).contains(&p.grazing_limit_deg));
        let off = (p.projector_position_mm[0].powi(2) + p.projector_position_mm[1].powi(2)).sqrt();
        assert!((149.999..=250.001).contains(&off), "{off}");
        assert!(
            (700.0..=1800.0 * 1.05).contains(&p.working_range_mm),
            "{}",
            p.working_range_mm
        );
        assert!(p.blobs.len() <= sc.max_blobs as usize);
    }
}

/// A scene of a bare bin at the world origin, nothing else.
fn bare_scene(seed: u64) -> Scene {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cfg = SceneConfig {
        support_probability: 0.0,
        max_bin_tilt_deg: 0.0,
        max_clutter: 0,
        max_distractors: 0,
        ..Default::default()
    };
    let mut bin = BinModel::published(5, &mut rng).unwrap();
    bin.flange = None;
    let mut s = Scene::sample(bin, &cfg, &mut rng);
    s.world_from_bin = Isometry3::translation(0.0, 0.0, bin.height_mm / 2.0);
    s
}

#[test]
fn depth_noise_follows_range_squared_at_the_configured_scale() {
    let mut cfg = small_config(128, 96);
    let scene = bare_scene(5);
    let cam = look_at(
        Point3::new(0.0, -300.0, 1300.0),
        Point3::new(0.0, 0.0, 100.0),
        0.3,
    );
    cfg.sensor = SensorConfig::ideal();
    let grid = PixelGrid::full(&cfg.intrinsics);
    let clean = render_with_camera(&scene, &cam, &cfg, &grid, 9, false)
        .unwrap()
        .unwrap();
    cfg.sensor.noise_at_working_range_mm = (0.1, 1.0);
    let noisy = render_with_camera(&scene, &cam, &cfg, &grid, 9, false)
        .unwrap()
        .unwrap();
    let sigma_ref = noisy.sensor.noise_at_working_range_mm;
    assert!((0.1..1.0).contains(&sigma_ref));
    let r_ref = noisy.sensor.working_range_mm;
    let norm = |p: &[f32; 3]| {
        ((p[0] as f64).powi(2) + (p[1] as f64).powi(2) + (p[2] as f64).powi(2)).sqrt()
    };
    let z: Vec<f64> = clean
        .cloud
        .points()
        .iter()
        .zip(noisy.cloud.points())
        .filter(|(a, b)| a[2] > 0.0 && b[2] > 0.0)
        .map(|(a, b)| {
            let r = norm(a);
            (norm(b) - r) / (sigma_ref * (r / r_ref).powi(2))
        })
        .collect();
    assert!(z.len() > 5000);
    let mean = z.iter().sum::<f64>() / z.len() as f64;
    let std = (z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / z.len() as f64).sqrt();
    assert!(
        mean.abs() < 0.05 && (std - 1.0).abs() < 0.05,
        "normalised noise mean {mean} std {std}"
    );
}

#[test]
fn grazing_dropouts_and_projector_shadows() {
    let cfg = small_config(128, 96);
    let scene = bare_scene(6);
    // Looking at the floor at a grazing angle: incidence from about 60 to 85 degrees.
    let cam = look_at(
        Point3::new(0.0, -1500.0, 500.0),
        Point3::new(0.0, 0.0, 0.0),
        0.0,
    );
    let grid = PixelGrid::full(&cfg.intrinsics);
    let mut sensor = SensorParams::sample(
        &SensorConfig::ideal(),
        1500.0,
        128,
        96,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    sensor.grazing_limit_deg = 72.0;
    let scan =
        PreparedView::new(&scene, &cam, &cfg.intrinsics, &sensor).render(&grid, &sensor, 1, false);
    let floor_normal = cam.rotation * Vector3::z();
    let world_from_cam = cam.inverse();
    let mut floor_valid = 0;
    let mut max_inc: f64 = 0.0;
    for p in scan.points.iter().filter(|p| p[2] > 0.0) {
        let q = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        if (world_from_cam * Point3::from(q)).z.abs() < 0.5 {
            floor_valid += 1;
            max_inc = max_inc.max((-floor_normal.dot(&q.normalize())).acos().to_degrees());
        }
    }
    assert!(floor_valid > 500);
    assert!(
        max_inc <= 72.0 + 1e-3,
        "valid floor point at {max_inc} deg incidence"
    );
    assert!(scan.stats.grazing > 500, "{:?}", scan.stats);
    assert_eq!(scan.stats.shadow, 0);

    // A projector 200 mm to the side: the bin's walls shadow the floor beside them.
    let top = look_at(
        Point3::new(0.0, 0.0, 1400.0),
        Point3::new(0.0, 0.0, 0.0),
        0.0,
    );
    let mut sensor = SensorParams::sample(
        &SensorConfig::ideal(),
        1400.0,
        128,
        96,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let lit =
        PreparedView::new(&scene, &top, &cfg.intrinsics, &sensor).render(&grid, &sensor, 1, false);
    sensor.projector_position_mm = [200.0, 0.0, 0.0];
    let shaded =
        PreparedView::new(&scene, &top, &cfg.intrinsics, &sensor).render(&grid, &sensor, 1, false);
    assert_eq!(lit.stats.shadow, 0);
    let frac = shaded.stats.shadow as f64 / shaded.stats.pixels as f64;
    eprintln!("shadow fraction {frac:.4}, grazing {:?}", scan.stats);
    assert!(frac > 0.005 && frac < 0.2, "shadow fraction {frac}");
    // Shadowed pixels are exactly the ones that went missing.
    let lost = lit
        .points
        .iter()
        .zip(&shaded.points)
        .filter(|(a, b)| a[2] > 0.0 && b[2] == 0.0)
        .count();
    assert_eq!(lost as u64, shaded.stats.shadow);
}

#[test]
fn flying_pixels_appear_only_with_discontinuities() {
    let mut cfg = small_config(128, 96);
    cfg.sensor = SensorConfig::ideal();
    let grid = PixelGrid::full(&cfg.intrinsics);
    let scene = bare_scene(7);
    let cam = look_at(
        Point3::new(100.0, -200.0, 1200.0),
        Point3::new(0.0, 0.0, 100.0),
        0.0,
    );
    let none = render_with_camera(&scene, &cam, &cfg, &grid, 3, false)
        .unwrap()
        .unwrap();
    assert_eq!(none.stats.flying, 0);
    cfg.sensor.flying_probability = (1.0, 1.0);
    let all = render_with_camera(&scene, &cam, &cfg, &grid, 3, false)
        .unwrap()
        .unwrap();
    let frac = all.stats.flying as f64 / all.stats.pixels as f64;
    // Edges of a bin are lines: a few percent of pixels, never most of them.
    assert!(frac > 0.005 && frac < 0.15, "flying fraction {frac}");
    let moved = none
        .cloud
        .points()
        .iter()
        .zip(all.cloud.points())
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(moved as u64, all.stats.flying);
}

#[test]
fn out_of_view_bins_are_not_samples() {
    let cfg = small_config(64, 48);
    let grid = PixelGrid::full(&cfg.intrinsics);
    let scene = bare_scene(8);
    // Looking at the floor 3 m away from the bin.
    let away = look_at(
        Point3::new(3000.0, 0.0, 1200.0),
        Point3::new(3000.0, 0.0, 0.0),
        0.0,
    );
    assert!(render_with_camera(&scene, &away, &cfg, &grid, 1, false)
        .unwrap()
        .is_none());
    // Half the bin out of the image.
    let half = look_at(
        Point3::new(300.0, 0.0, 1000.0),
        Point3::new(300.0, 0.0, 0.0),
        0.0,
    );
    assert!(render_with_camera(&scene, &half, &cfg, &grid, 1, false)
        .unwrap()
        .is_none());

    // A writer whose viewpoints mostly miss: given-up views are counted, not written.
    let dir = tempfile::tempdir().unwrap();
    let mut config = small_config(64, 48);
    config.view.attempts = 1;
    config.view.max_aim_offset_fraction = 2.5;
    let spec = DatasetSpec {
        root: dir.path().to_path_buf(),
        train_scenes: 3,
        val_scenes: 0,
        test_scenes: 0,
        views_per_scene: 6,
        seed: 5,
        test_seed: None,
        config,
        previews: false,
        exr_compression: bin_synth::dataset::DEFAULT_EXR_COMPRESSION,
    };
    let report = write_dataset(&spec, &|| {}).unwrap();
    assert!(report.train.skipped > 0, "{report:?}");
    assert_eq!(report.train.scans + report.train.skipped, 18);
    let ds = Dataset::open(
        &dir.path().join("dataset.json"),
        &dir.path().join(LINES_DIR_NAME),
    )
    .unwrap();
    assert_eq!(ds.len(Split::Train), report.train.scans as usize);
}

fn tiny_spec(root: &std::path::Path, seed: u64) -> DatasetSpec {
    DatasetSpec {
        root: root.to_path_buf(),
        train_scenes: 2,
        val_scenes: 1,
        test_scenes: 1,
        views_per_scene: 2,
        seed,
        test_seed: None,
        config: small_config(64, 48),
        previews: true,
        exr_compression: bin_cloud::ExrCompression::Zip16,
    }
}

#[test]
fn written_dataset_loads_back_through_bin_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let spec = tiny_spec(dir.path(), 11);
    let report = write_dataset(&spec, &|| {}).unwrap();
    assert_eq!(
        report.total_scans() + report.train.skipped + report.val.skipped + report.test.skipped,
        8
    );
    let ds = Dataset::open(
        &dir.path().join("dataset.json"),
        &dir.path().join(LINES_DIR_NAME),
    )
    .unwrap();
    let planned = plan_scenes(&spec);
    let mut checked = 0;
    for split in [Split::Train, Split::Val, Split::Test] {
        for i in 0..ds.len(split) {
            let s = ds.load(split, i).unwrap();
            let view: u32 = s.scan_path.file_name().unwrap().to_str().unwrap()[5..8]
                .parse()
                .unwrap();
            let p = planned.iter().find(|p| p.dir == s.scene).unwrap();
            assert_eq!(p.split, split.name());
            let truth = render_planned(&spec, p, view).unwrap().unwrap();
            assert_eq!(
                s.transform_bin_to_camera,
                truth.truth.transform_bin_to_camera
            );
            assert_eq!(s.cloud, truth.cloud);
            assert_eq!(s.bin_height_mm, truth.truth.bin_height_mm);
            assert!(s.info.is_synthetic);
            assert_eq!(s.segments_camera_mm.len(), 4);
            for (a, b) in s
                .segments_camera_mm
                .iter()
                .zip(&truth.truth.segments_camera_mm)
            {
                for k in 0..6 {
                    assert!((a[k] - b[k]).abs() < 1e-9, "{a:?} vs {b:?}");
                }
            }
            assert!(s.info.model_path.is_file());
            let png = dir
                .path()
                .join("previews")
                .join(&s.scene)
                .join(format!("scan_{view:03}.png"));
            assert!(png.is_file());
            checked += 1;
        }
    }
    assert!(checked >= 6, "only {checked} scans written");
}

fn all_files(root: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_identical_bytes_on_any_thread_count() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    write_dataset(&tiny_spec(a.path(), 21), &|| {}).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    one.install(|| write_dataset(&tiny_spec(b.path(), 21), &|| {}))
        .unwrap();
    write_dataset(&tiny_spec(c.path(), 22), &|| {}).unwrap();
    let (fa, fb, fc) = (
        all_files(a.path()),
        all_files(b.path()),
        all_files(c.path()),
    );
    assert!(fa.len() > 10);
    assert!(fa == fb, "same seed, different files");
    let json = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n == "dataset.json")
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(json(&fa), json(&fc));
}

#[test]
fn stream_is_reproducible_and_the_producer_thread_matches() {
    let cfg = StreamConfig {
        synth: small_config(128, 96),
        output_width: 64,
        output_height: 48,
        mode: StreamMode::LoaderPixels,
    };
    let a: Vec<SynthSample> = SynthStream::new(cfg.clone(), 9)
        .unwrap()
        .take(4)
        .map(Result::unwrap)
        .collect();
    let rx = bin_synth::spawn_stream(cfg.clone(), 9, 2).unwrap();
    let b: Vec<SynthSample> = rx.iter().take(4).map(Result::unwrap).collect();
    assert_eq!(a, b);
    let c: Vec<SynthSample> = SynthStream::new(cfg, 10)
        .unwrap()
        .take(1)
        .map(Result::unwrap)
        .collect();
    assert_ne!(a[0].truth, c[0].truth);
}

fn depth_summary(ss: &[SynthSample]) -> (f64, f64, f64, f64) {
    let mut z: Vec<f32> = ss
        .iter()
        .flat_map(|s| s.cloud.points().iter().filter(|p| p[2] > 0.0).map(|p| p[2]))
        .collect();
    z.sort_by(f32::total_cmp);
    let n = ss.iter().map(|s| s.cloud.len()).sum::<usize>();
    let q = |f: f64| z[((z.len() - 1) as f64 * f) as usize] as f64;
    (z.len() as f64 / n as f64, q(0.1), q(0.5), q(0.9))
}

#[test]
fn rendering_loader_pixels_agrees_with_render_then_resize() {
    let base = small_config(258, 193);
    let mk = |mode, fly: Option<(f64, f64)>| {
        let mut synth = base.clone();
        if let Some(f) = fly {
            synth.sensor.flying_probability = f;
        }
        let cfg = StreamConfig {
            synth,
            output_width: 64,
            output_height: 48,
            mode,
        };
        SynthStream::new(cfg, 12)
            .unwrap()
            .take(12)
            .map(Result::unwrap)
            .collect::<Vec<_>>()
    };
    // Without flying pixels (decided from neighbours at each resolution) the two are identical.
    let a = mk(StreamMode::LoaderPixels, Some((0.0, 0.0)));
    let b = mk(StreamMode::RenderThenResize, Some((0.0, 0.0)));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.cloud, y.cloud);
        assert_eq!(x.truth, y.truth);
    }
    // With them, the statistics agree.
    let a = mk(StreamMode::LoaderPixels, None);
    let b = mk(StreamMode::RenderThenResize, None);
    let (sa, sb) = (depth_summary(&a), depth_summary(&b));
    eprintln!("valid fraction, depth q10/q50/q90: loader pixels {sa:?}, render+resize {sb:?}");
    assert!(
        (sa.0 - sb.0).abs() < 0.01,
        "valid fraction {sa:?} vs {sb:?}"
    );
    for (x, y) in [(sa.1, sb.1), (sa.2, sb.2), (sa.3, sb.3)] {
        assert!((x - y).abs() / y < 0.01, "depth quantiles {sa:?} vs {sb:?}");
    }
}

#[test]
fn small_scene_statistics_snapshot() {
    let cfg = StreamConfig {
        synth: small_config(128, 96),
        output_width: 128,
        output_height: 96,
        mode: StreamMode::LoaderPixels,
    };
    let s = SynthStream::new(cfg, 2024)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let r3 = |v: f64| (v * 1000.0).round() / 1000.0;
    let summary = serde_json::json!({
        "stats": s.stats,
        "valid_points": s.cloud.valid_count(),
        "bin_dims_mm": s.truth.bin_dims_mm.map(r3),
        "bin_model_id": s.truth.bin_model_id,
        "translation_mm": [r3(s.truth.transform_bin_to_camera[0][3]), r3(s.truth.transform_bin_to_camera[1][3]), r3(s.truth.transform_bin_to_camera[2][3])],
        "rim_in_view_fraction": r3(s.truth.rim_in_view_fraction),
        "noise_at_working_range_mm": r3(s.sensor.noise_at_working_range_mm),
        "blobs": s.sensor.blobs.len(),
    });
    insta::assert_yaml_snapshot!(summary);
}

#[test]
fn rows_in_parallel_give_the_serial_scan() {
    let cfg = small_config(128, 96);
    let grid = PixelGrid::full(&cfg.intrinsics);
    let scene = sample_scene(&cfg, 77, 11, None);
    let serial = (0..20u64)
        .find_map(|s| render_view(&scene, &cfg, &grid, s, false).unwrap())
        .unwrap();
    let parallel = render_view(&scene, &cfg, &grid, serial.scan_seed, true)
        .unwrap()
        .unwrap();
    assert_eq!(serial, parallel);
}

/// A minimum tilt keeps every sampled camera's optical axis between the two tilts from the
/// vertical (the angle between the camera axis and an upright bin's axis).
#[test]
fn camera_tilt_stays_between_min_and_max() {
    use bin_synth::render::sample_camera;
    let mut cfg = small_config(160, 120);
    cfg.view.min_tilt_deg = 20.0;
    cfg.view.max_tilt_deg = 40.0;
    cfg.view.distance_mm = (1200.0, 2200.0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut tilts = Vec::new();
    for seed in 0..40 {
        let scene = bare_scene(seed);
        if let Some(pose) = sample_camera(&scene, &cfg.intrinsics, &cfg.view, &mut rng) {
            // The optical axis (camera z) in world coordinates, against straight down.
            let axis = pose.rotation.inverse() * Vector3::z();
            tilts.push(
                axis.dot(&-Vector3::z())
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees(),
            );
        }
    }
    assert!(tilts.len() >= 20, "only {} views", tilts.len());
    for t in &tilts {
        assert!((19.999..=40.001).contains(t), "tilt {t} deg");
    }
    // The default draws from 0: some views are steeper than 20 deg from the vertical's side.
    cfg.view.min_tilt_deg = 0.0;
    let low = (0..40)
        .filter_map(|s| sample_camera(&bare_scene(s), &cfg.intrinsics, &cfg.view, &mut rng))
        .filter(|p| {
            (p.rotation.inverse() * Vector3::z()).dot(&-Vector3::z()) > 20f64.to_radians().cos()
        })
        .count();
    assert!(
        low > 0,
        "no view within 20 deg of the vertical without a minimum"
    );
}
