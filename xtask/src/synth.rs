//! `cargo xtask synth`: render a synthetic dataset in the published layout (crate `bin-synth`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use bin_synth::{write_dataset, DatasetSpec, ExrCompression, SensorConfig, SynthConfig};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `cargo xtask synth`.
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Dataset root to write (dataset.json, scans/, bin_models/, lines/, previews/).
    #[arg(long)]
    pub out: PathBuf,
    /// Training scenes.
    #[arg(long, default_value_t = 75)]
    pub scenes: u32,
    /// Views (scans) per scene.
    #[arg(long, default_value_t = 20)]
    pub views: u32,
    /// Scan size WIDTHxHEIGHT, px (intrinsics scaled from the 2064x1544, fx = 2240 sensor).
    #[arg(long, default_value = "516x386")]
    pub size: String,
    /// Master seed (the same seed gives byte-identical files).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the test scenes (default: the default dataset's held-out test seed, never used
    /// in development; pass the same value as --seed for the master seed).
    #[arg(long, default_value_t = crate::defaults::TEST_SEED)]
    pub test_seed: u64,
    /// Held-out test scenes.
    #[arg(long, default_value_t = 0)]
    pub test_scenes: u32,
    /// Held-out validation scenes.
    #[arg(long, default_value_t = 0)]
    pub val_scenes: u32,
    /// Also write previews/<scene>/scan_NNN.png (depth colour map + ground-truth edges).
    #[arg(long)]
    pub previews: bool,
    /// EXR compression: rle (default; lossless, fast), zip16 (what OpenCV writes), zip1, piz,
    /// none.
    #[arg(long, default_value = "rle")]
    pub exr_compression: String,
    /// Largest fraction of the rim a view may leave outside the image (default 0.15; e.g.
    /// 0.4 for close views where the frame cuts the rim).
    #[arg(long, value_name = "FRACTION")]
    pub max_rim_outside: Option<f64>,
    /// Camera-to-rim distance range in mm (default 700 1800).
    #[arg(long, num_args = 2, value_names = ["NEAR", "FAR"])]
    pub distance_mm: Option<Vec<f64>>,
    /// A named, seeded stress set instead of the default scene distribution: 5 test scenes x
    /// 20 views in the published layout, seeded by the name (OUT is then the set's folder).
    /// The other options above it override its settings.
    #[arg(long, value_enum)]
    pub stress: Option<Stress>,
    /// With `--stress`: write the set's validation twin instead, 5 validation scenes (or
    /// `--val-scenes`) of the same condition from a seed of their own (the name's seed,
    /// salted; `--seed` does not apply), to tune on (`eval --split val`); the test scenes stay
    /// for figures only.
    #[arg(long, requires = "stress")]
    pub stress_val: bool,
}

/// Named stress conditions of `cargo xtask synth --stress` (see docs/refinement.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Stress {
    /// Close views: camera 500-900 mm from the rim, 20-40% of the rim outside the frame.
    Close,
    /// Clutter above the rim: every clutter object taller than the rim, up to 20 of them.
    TallClutter,
    /// A second bin beside the first: distractors are bins, up to 4.
    Neighbour,
    /// Dark bins with few returns: 20-40% of pixels drop out, noise 1-3 mm, large holes.
    Dark,
    /// Oblique views: the camera 20-40 deg off the bin's axis, from far.
    Oblique,
    /// Every bin flanged: a ledge 5-30 mm wide, 1-15 mm below the rim (a lip when near it).
    Flange,
    /// Every bin's walls drafted 2-5 deg.
    Draft,
    /// Every bin's outer corners rounded, radius 20-40 mm.
    Rounded,
    /// An ideal sensor, as another renderer's exact depth: no depth noise, no projector
    /// shadows, no flying pixels, no dropouts or holes, no grazing limit.
    Ideal,
}

impl Stress {
    /// The set's name and seed.
    pub fn name(self) -> &'static str {
        match self {
            Stress::Close => "close",
            Stress::TallClutter => "tall-clutter",
            Stress::Neighbour => "neighbour",
            Stress::Dark => "dark",
            Stress::Oblique => "oblique",
            Stress::Flange => "flange",
            Stress::Draft => "draft",
            Stress::Rounded => "rounded",
            Stress::Ideal => "ideal",
        }
    }

    /// A seed of the set's own (the bytes of its name), apart from every development seed.
    pub fn seed(self) -> u64 {
        fold_bytes(0x5757_5eed_u64, self.name().as_bytes())
    }

    /// The seed of the set's validation twin: the name's seed with the bytes of "/val"
    /// folded in, so that no validation scene repeats a test scene.
    pub fn val_seed(self) -> u64 {
        fold_bytes(self.seed(), b"/val")
    }

    /// The generator configuration of the set, from the default one.
    pub fn apply(self, c: &mut SynthConfig) {
        match self {
            Stress::Close => {
                c.view.distance_mm = (500.0, 900.0);
                c.view.max_rim_outside_fraction = 0.4;
            }
            Stress::TallClutter => {
                c.scene.max_clutter = 20;
                c.scene.tall_clutter_probability = 1.0;
            }
            Stress::Neighbour => {
                c.scene.max_distractors = 4;
                c.scene.distractor_bin_probability = 1.0;
            }
            Stress::Dark => {
                c.sensor.dropout_probability = (0.2, 0.4);
                c.sensor.noise_at_working_range_mm = (1.0, 3.0);
                c.sensor.max_blobs = 10;
                c.sensor.blob_radius_fraction = (0.03, 0.08);
            }
            Stress::Oblique => {
                c.view.min_tilt_deg = 20.0;
                c.view.max_tilt_deg = 40.0;
                c.view.distance_mm = (1200.0, 2200.0);
            }
            Stress::Flange => {
                c.construction.flange_probability = 1.0;
                c.construction.flange_width_mm = (5.0, 30.0);
            }
            Stress::Draft => {
                c.construction.draft_probability = 1.0;
                c.construction.draft_deg = (2.0, 5.0);
            }
            Stress::Rounded => {
                c.construction.rounded_probability = 1.0;
                c.construction.corner_radius_mm = Some((20.0, 40.0));
            }
            Stress::Ideal => c.sensor = SensorConfig::ideal(),
        }
    }
}

fn parse_compression(s: &str) -> anyhow::Result<ExrCompression> {
    Ok(match s.to_ascii_lowercase().as_str() {
        "none" => ExrCompression::None,
        "rle" => ExrCompression::Rle,
        "zip1" | "zips" => ExrCompression::Zip1,
        "zip16" | "zip" => ExrCompression::Zip16,
        "piz" => ExrCompression::Piz,
        other => bail!("--exr-compression {other:?}: expected none, rle, zip1, zip16 or piz"),
    })
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size {s:?}: expected WIDTHxHEIGHT, e.g. 516x386"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad height"))?;
    if w < 8 || h < 8 || w > 8192 || h > 8192 {
        bail!("--size {s:?}: each side must be within 8..=8192 px");
    }
    Ok((w, h))
}

/// `bytes` folded into the hash `h` (multiply, then xor each byte).
fn fold_bytes(h: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(h, |h, &b| h.wrapping_mul(0x100_0000_01b3) ^ u64::from(b))
}

/// Runs `cargo xtask synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let (w, h) = parse_size(&args.size)?;
    let mut config = SynthConfig::for_size(w, h);
    if let Some(st) = args.stress {
        st.apply(&mut config);
    }
    if let Some(f) = args.max_rim_outside {
        if !(0.0..1.0).contains(&f) {
            bail!("--max-rim-outside must be in [0, 1), got {f}");
        }
        config.view.max_rim_outside_fraction = f;
    }
    if let Some(d) = &args.distance_mm {
        match d.as_slice() {
            &[near, far] if near.is_finite() && near > 0.0 && far.is_finite() && far > near => {
                config.view.distance_mm = (near, far);
            }
            _ => bail!("--distance-mm needs NEAR FAR in mm with 0 < NEAR < FAR, got {d:?}"),
        }
    }
    let (train_scenes, val_scenes, test_scenes, seed, test_seed) = match args.stress {
        // The validation twin: its scenes come from the master seed's stream, here the
        // twin's own seed (the test seed is then unused).
        Some(st) if args.stress_val => (
            0,
            if args.val_scenes > 0 {
                args.val_scenes
            } else {
                5
            },
            0,
            st.val_seed(),
            st.seed(),
        ),
        Some(st) => (0, 0, 5, args.seed, st.seed()),
        None => (
            args.scenes,
            args.val_scenes,
            args.test_scenes,
            args.seed,
            args.test_seed,
        ),
    };
    let spec = DatasetSpec {
        root: args.out.clone(),
        train_scenes,
        val_scenes,
        test_scenes,
        views_per_scene: args.views,
        seed,
        test_seed: Some(test_seed),
        config,
        previews: args.previews,
        exr_compression: parse_compression(&args.exr_compression)?,
    };
    let total = (train_scenes + val_scenes + test_scenes) as u64 * args.views as u64;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} scans ({per_sec}, eta {eta})",
        )
        .context("progress bar template")?,
    );
    let start = Instant::now();
    let report = write_dataset(&spec, &|| bar.inc(1))
        .with_context(|| format!("writing the synthetic dataset to {}", args.out.display()))?;
    bar.finish();
    let secs = start.elapsed().as_secs_f64();
    let n = report.total_scans();
    println!(
        "wrote {n} scans ({} train / {} val / {} test; {} views given up) at {w}x{h} to {} in {secs:.1} s ({:.1} scans/s)",
        report.train.scans,
        report.val.scans,
        report.test.scans,
        report.train.skipped + report.val.skipped + report.test.skipped,
        args.out.display(),
        n as f64 / secs.max(1e-9),
    );
    println!(
        "lines dir: {}  bin models: {}",
        report.lines_dir.display(),
        report.model_ids.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    /// Every stress set's validation twin has a seed of its own, apart from every set's test
    /// seed and every other twin's.
    #[test]
    fn stress_validation_twins_have_seeds_of_their_own() {
        let sets = Stress::value_variants();
        let mut seeds: Vec<u64> = sets.iter().map(|s| s.seed()).collect();
        seeds.extend(sets.iter().map(|s| s.val_seed()));
        let n = seeds.len();
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(seeds.len(), n);
        assert_eq!(n, 2 * sets.len());
    }

    /// The ideal set's sensor drops next to nothing: a view of its twin misses at most 1% of
    /// its pixels (rays that meet no solid: the scene's far edge, slivers between solids),
    /// and fewer than the default sensor's view of the same scene (shadows, grazing angles,
    /// blobs, dropouts).
    #[test]
    fn the_ideal_set_drops_next_to_nothing() {
        let ideal = twin_view(Stress::Ideal, 5, 0, 0);
        let n = ideal.cloud.points().len();
        let missing = n - ideal.cloud.valid_count();
        assert!(missing * 100 <= n, "{missing} of {n} missing");
        // (The default generator's sensor, on the ideal twin's scene.)
        let config = SynthConfig::for_size(516, 386);
        let seeds = (Stress::Ideal.val_seed(), Stress::Ideal.seed());
        let real = val_scene_view(config, 5, seeds, 0, 0);
        let real_missing = n - real.cloud.valid_count();
        assert!(
            real_missing > 2 * missing,
            "{real_missing} against {missing}"
        );
    }

    /// View `view` of validation scene `scene` of a dataset of `val_scenes` such scenes (20
    /// views each) drawn with `config` from `seed` (`test_seed` for its test scenes), rendered
    /// in memory as `xtask synth` writes it.
    fn val_scene_view(
        config: SynthConfig,
        val_scenes: u32,
        (seed, test_seed): (u64, u64),
        scene: usize,
        view: u32,
    ) -> bin_synth::SynthSample {
        let spec = DatasetSpec {
            root: std::path::PathBuf::new(),
            train_scenes: 0,
            val_scenes,
            test_scenes: 0,
            views_per_scene: 20,
            seed,
            test_seed: Some(test_seed),
            config,
            previews: false,
            exr_compression: ExrCompression::Rle,
        };
        let planned = bin_synth::dataset::plan_scenes(&spec);
        assert_eq!(planned[scene].dir, format!("synth_val_{scene:04}"));
        bin_synth::dataset::render_planned(&spec, &planned[scene], view)
            .unwrap()
            .expect("the view renders")
    }

    /// View `view` of scene `scene` of a stress set's validation twin of `val_scenes` scenes
    /// (`xtask synth --stress NAME --stress-val --val-scenes N`), rendered in memory.
    fn twin_view(
        stress: Stress,
        val_scenes: u32,
        scene: usize,
        view: u32,
    ) -> bin_synth::SynthSample {
        let mut config = SynthConfig::for_size(516, 386);
        stress.apply(&mut config);
        let seeds = (stress.val_seed(), stress.seed());
        val_scene_view(config, val_scenes, seeds, scene, view)
    }

    /// View `view` of scene `scene` of the default dataset's validation split rendered at
    /// `size` (width, height; the intrinsics scaled from the sensor's as `xtask synth --size`
    /// does: the same scenes and poses at every size).
    fn val_view(size: (u32, u32), scene: usize, view: u32) -> bin_synth::SynthSample {
        use crate::defaults;
        assert_eq!(defaults::VIEWS, 20);
        let config = SynthConfig::for_size(size.0, size.1);
        let seeds = (defaults::SEED, defaults::TEST_SEED);
        val_scene_view(config, defaults::VAL_SCENES, seeds, scene, view)
    }

    /// The refined solver's pose on a rendered view with the height alone, from four segments
    /// (score 1 each), and its errors against the view's truth.
    fn solve_height_only(
        sample: &bin_synth::SynthSample,
        segments_mm: Vec<[f64; 6]>,
    ) -> (binpose::pipeline::Estimate, pose_metrics::PoseErrors) {
        let scores = vec![1.0; segments_mm.len()];
        solve_height_only_scored(sample, segments_mm, scores)
    }

    /// [`solve_height_only`] with the segments' scores.
    fn solve_height_only_scored(
        sample: &bin_synth::SynthSample,
        segments_mm: Vec<[f64; 6]>,
        scores: Vec<f64>,
    ) -> (binpose::pipeline::Estimate, pose_metrics::PoseErrors) {
        solve_scored(sample, segments_mm, scores, None)
    }

    /// [`solve_height_only_scored`] with the user's `top` (length, width) when given.
    fn solve_scored(
        sample: &bin_synth::SynthSample,
        segments_mm: Vec<[f64; 6]>,
        scores: Vec<f64>,
        top: Option<[f64; 2]>,
    ) -> (binpose::pipeline::Estimate, pose_metrics::PoseErrors) {
        use binpose::pipeline::{solve, BinSize, Detections, SolverKind};
        let dets = Detections {
            scores,
            segments_mm,
        };
        let [_, _, h] = sample.truth.bin_dims_mm;
        let size = BinSize::new(h, top).unwrap();
        let e = solve(&dets, &size, SolverKind::Refined, &sample.cloud).unwrap();
        let truth =
            binpose_geom::Pose::from_matrix4_row_major(&sample.truth.transform_bin_to_camera)
                .unwrap();
        let err = pose_metrics::pose_errors(
            truth.rotation.matrix(),
            &truth.translation_mm,
            e.pose.rotation.matrix(),
            &e.pose.translation_mm,
        )
        .unwrap();
        (e, err)
    }

    /// Asserts that a pose is within `limit` cm and `limit` degrees of the truth and, when
    /// `top` is given, that its top is within `top.1` mm of `top.0` on each axis.
    fn assert_close(
        e: &binpose::pipeline::Estimate,
        err: &pose_metrics::PoseErrors,
        limit: f64,
        top: Option<([f64; 2], f64)>,
    ) {
        let found = e.top_mm.unwrap_or([f64::NAN; 2]);
        assert!(
            err.e_te_cm < limit && err.e_re_deg < limit,
            "{:.3} cm {:.3} deg, top {found:?}, fit {:?}, support {:?}",
            err.e_te_cm,
            err.e_re_deg,
            e.fit,
            e.support_mm
        );
        if let Some((want, tol)) = top {
            assert!(
                (found[0] - want[0]).abs() < tol && (found[1] - want[1]).abs() < tol,
                "top {found:?}, want {want:?}"
            );
        }
    }

    /// View 5 of scene 2 of the flange set's 15-scene validation twin: a bin 350 x 260 mm
    /// seen 28 degrees off its axis, its flange about 20 mm wide and 10 mm below the rim, and
    /// the shipped network's four segments on that view. With the height alone the first fit
    /// settles on the flange's outline (388 x 285 mm) with its plane tilted between flange and
    /// rim, 4.5 mm sunk into the support. Inside that outline the rim's face is a step up on
    /// three sides (`ledge_step`): shrunk to the step side by side and moved onto the face's
    /// own plane, the fit is the bin's (before, a lift onto the bin's height above the support
    /// found it).
    #[test]
    fn a_fit_sunk_onto_a_flange_is_taken_onto_the_rim() {
        let sample = twin_view(Stress::Flange, 15, 2, 5);
        let segments_mm = vec![
            [203.879, -74.930, 1427.185, 62.687, 141.437, 1498.661],
            [208.812, -76.783, 1433.237, -82.982, -226.270, 1278.970],
            [-78.313, -231.339, 1280.307, -230.459, -9.679, 1352.749],
            [64.998, 140.669, 1497.653, -226.230, -9.767, 1344.636],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.3, Some(([350.1, 259.7], 3.0)));
        assert!(e.reliable, "{:?}", e.fit);
    }

    /// View 9 of validation scene 4 of the default dataset (`crate::defaults`; the scenes do
    /// not depend on how many training scenes come before them): a 350 x 260 mm bin, and the shipped network's four
    /// segments on that view. With the height alone the rounds measure the top about a
    /// millimetre short and their best coarse fit is 0.19 degrees off in yaw; on the
    /// full-resolution points it scores 0.904, a few thousandths above its own refinement, so
    /// without the polish of `RefineConfig::polish_start` it was the result.
    #[test]
    fn the_height_only_fit_is_polished_at_full_resolution() {
        let sample = val_view(crate::defaults::SIZE, 4, 9);
        let segments_mm = vec![
            [101.175, -22.544, 1603.444, -39.431, 172.609, 1670.760],
            [106.406, -25.119, 1608.535, -172.353, -189.861, 1490.185],
            [-165.720, -194.263, 1496.691, -314.678, 7.660, 1567.324],
            [-39.157, 174.786, 1670.561, -315.161, 7.281, 1562.281],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.1, None);
    }

    /// Seed of a larger validation set, 400 scans of the default distribution (`cargo xtask
    /// synth --out data/val400 --scenes 0 --val-scenes 20 --seed 20261225`; evaluated with
    /// `--split val`), apart from the master seed's scenes and from the test seed: for choices
    /// the 100 validation scans cannot tell apart (docs/robust-solver.md).
    const VAL400_SEED: u64 = 20_261_225;

    /// View 0 of scene 13 of the 400-scan validation set ([`VAL400_SEED`]): a 661 x
    /// 210 mm bin among large boxes, the network lost (its four segments draw about 430 x 400
    /// mm; the paper's pose is 66 degrees off). With the height alone the top measured from
    /// them settled on a box's top beside the bin (441 x 350 mm, 36 cm off, score 0.66): not
    /// reliable, yet above the weak fits' floor, so the scan's own rim was not tried. It is
    /// now, and gives the bin.
    #[test]
    fn an_unreliable_height_only_fit_tries_the_scans_rim() {
        use crate::defaults;
        let config = SynthConfig::for_size(defaults::SIZE.0, defaults::SIZE.1);
        let seeds = (VAL400_SEED, defaults::TEST_SEED);
        let sample = val_scene_view(config, 20, seeds, 13, 0);
        let segments_mm = vec![
            [175.067, -149.938, 1356.298, -250.052, -158.421, 1324.160],
            [-262.820, -161.066, 1331.771, -198.107, 230.439, 1512.787],
            [233.473, 243.574, 1553.551, -198.679, 232.587, 1521.710],
            [182.482, -145.497, 1369.167, 246.349, 252.356, 1547.884],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.3, Some(([660.6, 209.8], 5.0)));
        assert!(e.reliable, "{:?}", e.fit);
    }

    /// View 16 of scene 7 of the dark set's 15-scene validation twin: a dark 440 x 205 mm bin
    /// with few returns, and the shipped network's four segments on that view (they fit the
    /// scan weakly). Among the scan's rim candidates at the bin's height was a 123 x 69 mm
    /// patch whose plane faces away from the camera (110 degrees from the line of sight):
    /// refined to 217 x 123 mm it outscored the bin's rim (0.83 against
    /// 0.70) and was flagged reliable 34 cm off. A candidate that does not face the camera is
    /// no rim.
    #[test]
    fn a_patch_facing_away_from_the_camera_is_not_the_rim() {
        let sample = twin_view(Stress::Dark, 15, 7, 16);
        let segments_mm = vec![
            [472.620, 69.102, 978.995, 31.431, 369.773, 911.369],
            [475.244, 75.386, 978.216, 44.369, -354.506, 1181.164],
            [85.790, -354.247, 1181.208, -364.225, -52.401, 1118.078],
            [51.358, 368.219, 904.742, -365.939, -55.747, 1124.012],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.3, Some(([440.0, 205.0], 5.0)));
    }

    /// View 2 of scene 6 of the dark set's 15-scene validation twin: a dark 577 x 225 mm bin,
    /// the network's four segments fitting the scan weakly. Of the two rim candidates from the
    /// scan, one refined to the bin (574 x 223 mm, both axes measured, score 0.75); the other,
    /// an 88 x 69 mm patch seen 62 degrees off its normal, measured neither axis and scored
    /// 0.81 for the little outline its guessed top had to cover: it won, 69 cm off. A top
    /// measured along an axis ranks first (`FitRank`).
    #[test]
    fn a_measured_top_outranks_a_guessed_one() {
        let sample = twin_view(Stress::Dark, 15, 6, 2);
        let segments_mm = vec![
            [397.155, -210.214, 1156.142, 211.805, 144.872, 1346.812],
            [371.995, -193.161, 1153.536, -197.755, -430.234, 1053.356],
            [243.634, 127.807, 1327.696, -384.689, -118.184, 1209.358],
            [-189.340, -455.554, 1021.806, -361.694, -99.704, 1195.314],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.3, None);
    }

    /// View 7 of scene 3 of the dark set's 15-scene validation twin: a dark 521 x 320 mm bin
    /// whose 18 mm flange lies 12.4 mm below its 5 mm rim, and the network's four segments on
    /// that view (about 690 mm long: they fit the scan weakly). With the height alone the fit
    /// sat on the flange (553 x 353 mm, 1.24 cm off) and was flagged reliable: the rim, more
    /// than twice the plane band above it, was out of reach of the measurement's and the
    /// score's levels. The heights' profile across each side steps up 12 mm where the flange
    /// ends (`ledge_step` looks up to 20 mm), and the fit is taken off the ledge.
    #[test]
    fn a_rim_far_above_its_flange_is_the_top() {
        let sample = twin_view(Stress::Dark, 15, 3, 7);
        let segments_mm = vec![
            [386.086, -325.860, 1373.550, -304.478, -321.189, 1406.769],
            [411.474, 289.311, 1350.916, -287.301, 298.891, 1393.101],
            [-277.706, -359.822, 1393.264, -260.431, 327.837, 1384.707],
            [383.185, -361.256, 1364.250, 407.545, 320.968, 1348.752],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.1, Some(([520.9, 320.1], 4.0)));
    }

    /// View 1 of scene 14 of the dark set's 15-scene validation twin: a dark 710 x 350 mm bin
    /// whose 23 mm flange lies 7.7 mm below its 5.6 mm rim, under 1-3 mm of noise, and the
    /// network's four segments on that view. To a histogram of their heights rim and flange
    /// are one level; with the height alone the fit settled on the flange's outline (752 x
    /// 391 mm, 0.77 cm off). Across each side the heights' profile steps up where the flange
    /// ends (`ledge_step`), and the fit is taken off the ledge onto the rim.
    #[test]
    fn a_noisy_rim_a_step_above_its_flange_is_the_top() {
        let sample = twin_view(Stress::Dark, 15, 14, 1);
        let segments_mm = vec![
            [485.444, 72.527, 1593.950, -328.506, 269.537, 1434.941],
            [372.027, -398.194, 1510.615, -421.958, -233.881, 1337.545],
            [-309.843, 302.736, 1423.545, -434.741, -228.827, 1313.955],
            [500.335, 88.216, 1599.544, 375.268, -435.924, 1492.105],
        ];
        let (e, err) = solve_height_only(&sample, segments_mm);
        assert_close(&e, &err, 0.2, Some(([710.3, 349.9], 4.0)));
    }

    /// View 4 of scene 0 of the close set's 5-scene validation twin (`xtask synth --stress
    /// close --stress-val`): a 710 x 350 mm bin seen from 0.7 m, the frame cutting one end of
    /// its rim 60 mm short of the corner, and the shipped network's four segments on that view.
    /// With the height alone the cut end stayed where the rim leaves the image (596 mm long,
    /// 5.7 cm off); deeper in the bin that end's wall is in view, and its inner face with the
    /// walls' thickness places it.
    #[test]
    fn a_rim_cut_by_the_frame_ends_at_its_inner_wall() {
        let sample = twin_view(Stress::Close, 5, 0, 4);
        let segments_mm = vec![
            [206.284, -170.827, 939.173, -112.735, -213.624, 881.333],
            [131.445, 400.682, 1075.578, -181.565, 367.940, 1011.049],
            [-116.059, -211.693, 874.470, -186.897, 366.987, 1003.267],
            [209.447, -170.759, 937.363, 146.044, 403.210, 1059.225],
        ];
        let scores = vec![1.0, 1.0, 0.99999997, 0.99999994];
        let (e, err) = solve_height_only_scored(&sample, segments_mm, scores);
        assert_close(&e, &err, 0.3, Some(([710.3, 349.9], 5.0)));
    }

    /// View 2 of scene 0 of the tall-clutter set's five-scene validation twin: a 385 x 285 mm
    /// bin seen 27 degrees off its axis, boxes standing above its rim, and the shipped
    /// network's four segments on that view. Their guessed top is short: under it the posed
    /// outline lies inside the rim, over the boxes, and every measurement from it (and from
    /// the guess shrunk) ended on them (376 x 253 mm, 6.1 cm and 17.8 degrees off). From the
    /// guess grown by [`binpose_geom::topsize::GROWN_GUESS`] the outline lies on the rim and
    /// both axes measure the bin's. (Without the grown guess this view stays wrong with the
    /// outer sectors of the next test's rule; view 11, 10.8 cm off before either, is right
    /// with either.)
    #[test]
    fn a_guess_too_short_among_tall_clutter_grows_onto_the_rim() {
        let sample = twin_view(Stress::TallClutter, 5, 0, 2);
        let segments_mm = vec![
            [163.673, 9.074, 1476.380, 4.358, 156.225, 1550.230],
            [162.083, 19.841, 1475.700, -24.066, -245.713, 1591.531],
            [-0.060, 159.950, 1546.140, -183.171, -99.450, 1669.337],
            [-25.938, -239.696, 1584.341, -182.105, -96.005, 1671.247],
        ];
        let scores = vec![1.0, 1.0, 1.0, 0.99999997];
        let (e, err) = solve_height_only_scored(&sample, segments_mm, scores);
        assert_close(&e, &err, 0.3, Some(([384.75, 285.1], 6.0)));
        assert!(e.reliable, "fit {:?}", e.fit);
    }

    /// View 8 of scene 0 of the tall-clutter set's five-scene validation twin: the same bin
    /// seen 33 degrees off its axis, the frame cutting its rim, boxes filling it and standing
    /// above the rim, and the shipped network's four segments on that view. A measurement from
    /// a right pose (386 x 284 mm) took the boxes' tops, a level 3-10 mm above the rim, for the
    /// rim's face: a level filling the bin met every angular sector around the outline's centre,
    /// as the rim does. Only points in the outline's outer part now count for the sectors
    /// (`refine::topmost_level`); before, the fit ended 4.3 cm and 17.9 degrees off.
    #[test]
    fn boxes_just_above_the_rim_filling_the_bin_are_not_its_face() {
        let sample = twin_view(Stress::TallClutter, 5, 0, 8);
        let segments_mm = vec![
            [124.090, 37.702, 898.229, -134.675, 115.255, 747.766],
            [-144.274, 110.767, 742.987, -202.378, -226.398, 748.721],
            [60.079, -311.742, 902.954, -199.842, -241.654, 758.239],
            [120.020, 33.532, 906.703, 58.265, -302.707, 906.692],
        ];
        let scores = vec![0.99999997, 0.99999994, 0.99999991, 0.99999958];
        let (e, err) = solve_height_only_scored(&sample, segments_mm, scores);
        assert_close(&e, &err, 0.3, Some(([384.75, 285.1], 4.0)));
    }

    /// View 4 of scene 1 of the ideal sensor's 15-scene validation twin: a 630 x 498 mm bin
    /// seen from above, the frame cutting its near rim, and the shipped network's four
    /// segments on that view, with a tape measure's top 10 mm too long and too wide. The given
    /// top fits weakly everywhere; measured on the scan from it, the width is measured and the
    /// place is right (fit score 0.90 under the measured top), but under the given length it
    /// scores 0.39, below the given top turned 90 degrees (0.43, a third of its outline on
    /// the rim), which was the result. The measured place is now judged by the better of its
    /// fits, under the measured top and under the top it keeps.
    #[test]
    fn a_tape_measures_top_on_a_view_cut_by_the_frame_keeps_the_measured_place() {
        let sample = twin_view(Stress::Ideal, 15, 1, 4);
        let segments_mm = vec![
            [333.246, -184.185, 1372.515, -126.425, -144.439, 1371.960],
            [-125.874, -139.185, 1377.845, -63.880, 466.777, 1425.671],
            [381.937, 441.091, 1409.991, -64.682, 468.018, 1431.948],
            [338.133, -181.393, 1363.921, 389.180, 425.647, 1411.158],
        ];
        let scores = vec![1.0, 0.99999994, 0.99999994, 0.99999979];
        let [l, w, _] = sample.truth.bin_dims_mm;
        let top = [l + 10.0, w + 10.0];
        let (e, err) = solve_scored(&sample, segments_mm, scores, Some(top));
        assert_close(&e, &err, 0.3, None);
    }

    /// The shipped network's four segments (mm) and scores on view 6 of scene 5 of the close
    /// views' 15-scene validation twin.
    const CLOSE_5_6_SEGMENTS: [[f64; 6]; 4] = [
        [277.241, 310.830, 796.877, -124.609, 291.733, 964.411],
        [352.012, -156.003, 831.876, -41.573, -187.573, 990.854],
        [365.717, -163.718, 830.757, 284.177, 323.969, 793.368],
        [-35.435, -186.467, 985.971, -123.581, 288.221, 958.088],
    ];
    const CLOSE_5_6_SCORES: [f64; 4] = [1.0, 0.99999997, 0.99999991, 0.99999949];

    /// View 6 of scene 5 of the close views' 15-scene validation twin: a 520 x 451 mm bin
    /// less than a metre away, the frame cutting its rim on two sides, and the shipped
    /// network's four segments on that view, with the bin's top given exactly. The given top
    /// fits weakly (a third of its outline out of view); measured on the scan from it, the
    /// cut sides gave 449 x 375 mm, both axes taken as measured, and that top, turned 90
    /// degrees, was the result: 7.2 cm / 90 deg off. A side measured much shorter (over 30
    /// mm) than the given side it would play was cut (`agreeing_axes` in the pipeline): the
    /// 449 mm is the width, the length keeps the given 520 mm.
    #[test]
    fn a_given_top_is_not_replaced_by_sides_the_frame_cut_short() {
        let sample = twin_view(Stress::Close, 15, 5, 6);
        let (segments_mm, scores) = (CLOSE_5_6_SEGMENTS.to_vec(), CLOSE_5_6_SCORES.to_vec());
        let [l, w, _] = sample.truth.bin_dims_mm;
        let (e, err) = solve_scored(&sample, segments_mm, scores, Some([l, w]));
        assert_close(&e, &err, 0.3, Some(([l, w], 4.0)));
    }

    /// The same view with the height alone: the top measured on the scan is 449 x 375 mm (the
    /// frame cut both sides), and the pose lies 7 cm off, turned 90 degrees. 0.91 of its
    /// outline is in the frame, and the rim covers 0.78 of that part: the frame is not why the
    /// rest is missing, so the flag counts the whole outline (`RELIABLE_MIN_COVERAGE_IN_VIEW`
    /// in the pipeline) and the pose stays flagged; counted over the part in the frame it
    /// passed (0.78 coverage, score 0.78 at the scan's noise).
    #[test]
    fn a_measured_top_with_rim_missing_inside_the_frame_stays_flagged() {
        let sample = twin_view(Stress::Close, 15, 5, 6);
        let (segments_mm, scores) = (CLOSE_5_6_SEGMENTS.to_vec(), CLOSE_5_6_SCORES.to_vec());
        let (e, err) = solve_scored(&sample, segments_mm, scores, None);
        let (fit, in_view) = (e.fit.unwrap(), e.in_view.unwrap());
        assert!(
            err.e_te_cm > 5.0 && in_view > 0.5 && fit.coverage >= 0.7,
            "{:.2} cm, fit {fit:?}, in view {in_view}",
            err.e_te_cm
        );
        assert!(
            !e.reliable,
            "{:.2} cm, fit {fit:?}, in view {in_view}",
            err.e_te_cm
        );
    }

    /// Four views of the close views' 15-scene validation twin, each bin's rim cut by the frame,
    /// and the shipped network's segments there, the top given exactly or as a tape measure's
    /// (each side 10 mm off). The given top fits weakly; measured on the scan from it, one axis
    /// is measured. Refined again under the kept top, a right place can score below a wrong one
    /// and a wrong place can be searched onto the right one: from the right place (scene 6,
    /// view 10: 0.30 under the kept top, 0.50 measured) the search of weak fits found one 12 cm
    /// off (0.36); on scene 8, view 0 a start refined under the kept top ended 7 cm off (0.58
    /// against 0.44, 0.75 measured); on scene 10, view 4, top exact, the measured place alone
    /// moved 4 cm off (0.33) and won on the measured score of the place it had left; on scene
    /// 0, view 12 the measured place was 12 cm off (0.49) and the search found the right one
    /// (0.62; 0.56 cm off there). The free-size fit's score now vouches only for a result at
    /// the place it measured (`same_place` in the pipeline), and that place refined as it is
    /// competes with a result that left it.
    #[test]
    fn a_given_top_keeps_the_place_measured_on_a_close_view_or_finds_a_better_one() {
        let views = [
            (
                6,
                10,
                [10.0, -10.0],
                [
                    [195.846, -168.387, 854.979, -114.239, 143.782, 1005.511],
                    [211.676, -157.330, 859.940, -60.919, -355.508, 688.665],
                    [-67.275, -361.131, 690.948, -392.053, -45.625, 834.450],
                    [-117.405, 143.830, 1008.122, -379.136, -47.398, 832.537],
                ],
                [1.0, 1.0, 1.0, 0.99999997],
                0.3,
            ),
            (
                8,
                0,
                [10.0, 10.0],
                [
                    [312.396, -179.609, 800.622, -189.419, -180.867, 849.173],
                    [294.424, 93.549, 928.247, -191.975, 87.039, 969.559],
                    [301.709, -179.821, 810.920, 292.832, 91.187, 937.379],
                    [-176.342, -183.202, 843.001, -187.261, 85.470, 961.029],
                ],
                [1.0, 1.0, 0.99999967, 0.99999955],
                0.3,
            ),
            (
                10,
                4,
                [0.0, 0.0],
                [
                    [264.405, -266.567, 795.216, -283.820, -324.977, 794.012],
                    [201.709, 62.845, 884.732, -324.101, -12.770, 891.361],
                    [251.296, -265.286, 797.679, 208.701, 60.256, 885.403],
                    [-265.493, -329.797, 794.475, -311.944, -5.473, 888.283],
                ],
                [1.0, 1.0, 0.99999964, 0.99999958],
                0.3,
            ),
            (
                0,
                12,
                [10.0, 10.0],
                [
                    [249.436, -216.488, 819.540, 36.393, -280.832, 818.337],
                    [26.130, -284.906, 816.101, -196.304, 297.499, 1166.570],
                    [238.190, -231.034, 851.839, 21.914, 345.681, 1191.930],
                    [32.977, 359.660, 1175.235, -192.162, 293.512, 1183.202],
                ],
                [1.0, 0.99999994, 0.99999991, 0.99999884],
                1.0,
            ),
        ];
        for (scene, view, off, segments_mm, scores, limit) in views {
            let sample = twin_view(Stress::Close, 15, scene, view);
            let [l, w, _] = sample.truth.bin_dims_mm;
            let top = [l + off[0], w + off[1]];
            let (e, err) = solve_scored(&sample, segments_mm.to_vec(), scores.to_vec(), Some(top));
            assert_close(&e, &err, limit, None);
        }
    }

    /// View 17 of scene 0 of the close views' five-scene validation twin: a 710 x 350 mm bin
    /// under a metre away, a third of its outline beyond the frame, the top given exactly, and
    /// the shipped network's four segments on that view. The pose is right (0.005 cm off), but
    /// its rim covers 64% of the outline and it scored 0.57: flagged. The flag now counts the
    /// coverage of the outline's part inside the frame (`RELIABLE_MIN_IN_VIEW` in the
    /// pipeline), where the rim covers all of it.
    #[test]
    fn a_right_pose_whose_rim_the_frame_cuts_is_reliable() {
        let sample = twin_view(Stress::Close, 5, 0, 17);
        let segments_mm = vec![
            [287.675, -346.427, 1137.558, -78.479, 137.063, 843.303],
            [47.231, -560.908, 1014.220, -306.880, -78.952, 730.682],
            [-97.771, 147.132, 843.802, -307.216, -69.918, 727.067],
            [295.286, -349.070, 1142.741, 55.954, -580.259, 1012.610],
        ];
        let scores = vec![1.0, 1.0, 1.0, 0.99999955];
        let [l, w, _] = sample.truth.bin_dims_mm;
        let (e, err) = solve_scored(&sample, segments_mm, scores, Some([l, w]));
        assert_close(&e, &err, 0.3, None);
        let fit = e.fit.unwrap();
        let in_view = e.in_view.unwrap();
        assert!(
            fit.coverage < 0.7 && in_view < 0.7,
            "{fit:?}, in view {in_view}"
        );
        assert!(e.reliable, "fit {fit:?}, in view {in_view}");
    }

    /// View 0 of scene 2 of the default validation split: a long, narrow bin (625 x 206 mm),
    /// its top given a tape measure's 10 mm too large on both sides, and the shipped network's
    /// four segments on that view. Under the given top the best fit scored 0.52, unreliable
    /// but above the weak fits' 0.5, so the top was not measured and the pose ended 0.52 cm /
    /// 2.8 deg off, 6 mm sunk into the support. A given top that fits unreliably is measured
    /// on the scan too (the measured top fits at 0.93, 0.05 cm off), and the better fit wins.
    #[test]
    fn a_tape_measures_top_that_fits_unreliably_is_measured_on_the_scan() {
        let sample = val_view((516, 386), 2, 0);
        let segments_mm = vec![
            [375.948, -219.290, 1433.710, -33.099, 141.119, 1653.999],
            [378.184, -208.907, 1430.960, 197.838, -387.395, 1417.359],
            [210.320, -393.361, 1423.813, -206.808, -30.528, 1645.285],
            [-23.282, 137.272, 1672.343, -200.724, -29.266, 1662.842],
        ];
        let [l, w, _] = sample.truth.bin_dims_mm;
        let top = [l + 10.0, w + 10.0];
        let (e, err) = solve_scored(&sample, segments_mm, vec![1.0; 4], Some(top));
        assert_close(&e, &err, 0.2, Some(([l, w], 5.0)));
        assert!(
            matches!(e.top_source, binpose::pipeline::TopSource::Scan { .. }),
            "{:?}",
            e.top_source
        );
        assert!(e.reliable, "fit {:?}", e.fit);
    }

    /// View 3 of scene 1 of the default validation split rendered at 1280 x 1024: a shallow
    /// 587 x 463 mm bin two metres away, its thin rim a few pixels wide, and the shipped
    /// network's four segments on that view. A plane step of the refinement under the
    /// segments' guessed top (25 mm short on each side) kept 12 points within its tolerance,
    /// all along one side and 0.3 mm apart across it; fitted freely they turned the plane by
    /// 85 degrees, and the fit ended on the bin's inner floor, 9.4 cm below the rim. Such
    /// points no longer move the plane (`MIN_PLANE_SPREAD_MM` in `refine`).
    #[test]
    fn a_thin_rim_far_away_at_another_resolution_is_the_top() {
        let sample = val_view((1280, 1024), 1, 3);
        let segments_mm = vec![
            [29.625, 211.315, 1692.977, -315.954, 33.466, 1757.061],
            [286.319, -231.849, 1860.949, 35.181, 215.567, 1698.102],
            [-69.371, -413.931, 1901.320, -316.612, 33.410, 1744.820],
            [280.452, -236.123, 1855.246, -61.799, -419.180, 1906.452],
        ];
        // (The network's scores as it gave them: with four equal scores the solvers take
        // other starts, which found the rim.)
        let scores = vec![1.0, 0.99999994, 0.99999976, 0.99999934];
        let (e, err) = solve_height_only_scored(&sample, segments_mm, scores);
        assert_close(&e, &err, 0.1, Some(([587.5, 463.4], 4.0)));
    }
}
