//! `binpose._native`: the Python module of binpose, a thin layer over the `binpose` crate.
//!
//! Everything here converts between numpy and the crate's types and maps errors to Python
//! exceptions; the algorithms are the crate's, so a pose from Python equals the CLI's. The
//! interpreter lock is released while scans are read, the network runs and the solvers work.

use std::path::PathBuf;
use std::sync::Mutex;

use bin_cloud::StructuredCloud;
use binpose::pipeline::{self, BinSize, SolverKind};
use binpose::report::Prediction as Report;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;

/// The one-line message the CLI prints for an error (`binpose: error: MESSAGE`).
fn message(e: &anyhow::Error) -> String {
    bin_cloud::error::printable(&format!("{e:#}").replace('\n', " "))
}

/// A `ValueError` with the CLI's message.
fn value_error(e: anyhow::Error) -> PyErr {
    PyValueError::new_err(message(&e))
}

/// An `OSError` when reading a file failed (not found, no permission, not a regular file), a
/// `ValueError` when the file was read and its content is wrong.
fn read_error(e: anyhow::Error) -> PyErr {
    let io = e
        .chain()
        .any(|c| c.downcast_ref::<std::io::Error>().is_some());
    if io {
        PyOSError::new_err(message(&e))
    } else {
        PyValueError::new_err(message(&e))
    }
}

fn solver_kind(name: &str) -> PyResult<SolverKind> {
    SolverKind::from_name(name).ok_or_else(|| {
        PyValueError::new_err(format!(
            "solver must be \"paper\", \"robust\" or \"refined\", got {name:?}"
        ))
    })
}

/// The cloud as an `(H, W, 3)` float32 array, mm, missing points 0.
fn cloud_to_array<'py>(py: Python<'py>, cloud: &StructuredCloud) -> Bound<'py, PyArray3<f32>> {
    let flat: Vec<f32> = cloud.points().iter().flatten().copied().collect();
    let array = Array3::from_shape_vec((cloud.height(), cloud.width(), 3), flat)
        .unwrap_or_else(|_| Array3::zeros((0, 0, 3)));
    array.into_pyarray(py)
}

/// Copies an `(H, W, 3)` float32 or float64 array into a cloud (one copy); NaN and infinite
/// points become missing points.
fn array_to_cloud(xyz: &Bound<'_, PyAny>) -> PyResult<StructuredCloud> {
    let described = || -> String {
        match xyz.cast::<PyUntypedArray>() {
            Ok(a) => format!(
                "a {} array of shape {:?}",
                a.dtype()
                    .str()
                    .map(|s| s.to_string())
                    .unwrap_or_else(|_| "?".into()),
                a.shape()
            ),
            Err(_) => xyz
                .get_type()
                .name()
                .map(|n| format!("a {n}"))
                .unwrap_or_else(|_| "an object".into()),
        }
    };
    let bad = || {
        PyValueError::new_err(format!(
            "xyz must be an (H, W, 3) float32 or float64 numpy array of X, Y, Z in mm, got {}",
            described()
        ))
    };
    let (h, w, points) = if let Ok(a) = xyz.cast::<PyArray3<f32>>() {
        grid_points(a, |c| c).ok_or_else(bad)??
    } else if let Ok(a) = xyz.cast::<PyArray3<f64>>() {
        grid_points(a, |c| c as f32).ok_or_else(bad)??
    } else {
        return Err(bad());
    };
    let mut cloud = StructuredCloud::new(w, h, points)
        .map_err(|e| PyValueError::new_err(format!("xyz: {e}")))?;
    cloud.sanitize_non_finite();
    Ok(cloud)
}

/// The points of an `(H, W, 3)` array as `(H, W, points)`, or `None` when its last axis is
/// not 3. The grid size is checked before anything is copied; a C-order buffer is read as is,
/// any other layout element by element.
#[allow(clippy::type_complexity)]
fn grid_points<T: numpy::Element + Copy>(
    a: &Bound<'_, PyArray3<T>>,
    to_f32: impl Fn(T) -> f32,
) -> Option<PyResult<(usize, usize, Vec<[f32; 3]>)>> {
    let a = match a.try_readonly() {
        Ok(a) => a,
        Err(e) => return Some(Err(PyValueError::new_err(e.to_string()))),
    };
    let view = a.as_array();
    let &[h, w, 3] = view.shape() else {
        return None;
    };
    if let Err(e) = bin_cloud::cloud::check_grid_size(w, h, "xyz") {
        return Some(Err(PyValueError::new_err(e.to_string())));
    }
    let p = |c: &[T]| [to_f32(c[0]), to_f32(c[1]), to_f32(c[2])];
    // `as_slice` also answers for Fortran order: only a C-order buffer is read as is.
    let flat = if a.is_c_contiguous() {
        a.as_slice().ok()
    } else {
        None
    };
    let points = match flat {
        Some(flat) => flat.chunks_exact(3).map(p).collect(),
        None => view
            .rows()
            .into_iter()
            .map(|r| [to_f32(r[0]), to_f32(r[1]), to_f32(r[2])])
            .collect(),
    };
    Some(Ok((h, w, points)))
}

/// Reads a scan (OpenEXR or PLY, as the `binpose` CLI reads them) into an `(H, W, 3)`
/// float32 array of camera-frame X, Y, Z in millimetres; missing points are 0. An
/// unorganised PLY gives shape `(1, N, 3)`.
///
/// Raises `OSError` when the file cannot be read and `ValueError` when it is not a valid scan.
#[pyfunction]
fn read_scan(py: Python<'_>, path: PathBuf) -> PyResult<Bound<'_, PyArray3<f32>>> {
    let scan = py
        .detach(|| binpose::io::read_scan(&path))
        .map_err(read_error)?;
    Ok(cloud_to_array(py, &scan.cloud))
}

/// Solves a bin pose from 3D line segments alone (no scan): `segments` `(N, 6)` rows
/// `[x1, y1, z1, x2, y2, z2]` in camera-frame mm, `scores` `(N,)` their confidences,
/// `bin_height` the bin's outer height in mm. `solver` is `"paper"` (the paper's procedure)
/// or `"robust"` (a rectangle fit; `bin_top` `(length, width)` in mm helps it). Returns the
/// 4 x 4 bin -> camera transform (mm) as a float64 array.
#[pyfunction]
#[pyo3(signature = (segments, scores, bin_height, solver = "paper", bin_top = None))]
fn pose_from_segments<'py>(
    py: Python<'py>,
    segments: Vec<Vec<f64>>,
    scores: Vec<f64>,
    bin_height: f64,
    solver: &str,
    bin_top: Option<(f64, f64)>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let geom_solver = match solver_kind(solver)? {
        SolverKind::Paper => binpose_geom::cases::Solver::Paper,
        SolverKind::Robust => binpose_geom::cases::Solver::Robust(Default::default()),
        SolverKind::Refined => {
            return Err(PyValueError::new_err(
                "the refined solver needs the scan: use Estimator.predict",
            ))
        }
    };
    let size = BinSize::new(bin_height, bin_top.map(|(l, w)| [l, w])).map_err(value_error)?;
    let case = binpose_geom::cases::Case {
        lines: segments,
        scores,
        bin_height: size.height_mm,
        normalized: None,
        bin_length: size.top_mm.map(|t| t[0]),
        bin_width: size.top_mm.map(|t| t[1]),
    };
    let pose = py
        .detach(|| binpose_geom::cases::solve_case(&case, &geom_solver))
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(matrix(py, pose.to_matrix4_row_major()))
}

fn matrix(py: Python<'_>, m: [[f64; 4]; 4]) -> Bound<'_, PyArray2<f64>> {
    let flat: Vec<f64> = m.iter().flatten().copied().collect();
    Array2::from_shape_vec((4, 4), flat)
        .unwrap_or_else(|_| Array2::zeros((4, 4)))
        .into_pyarray(py)
}

/// A trained LeTR 3D model, ready to estimate bin poses.
///
/// `Estimator()` loads the model shipped with binpose (built into the package);
/// `Estimator("path/to/model")` a bundle made by `cargo xtask train` (a folder with
/// `model.json` and `model.safetensors`, or one of those files). Raises `OSError` when the
/// model cannot be loaded. `flip_views` (1, 2 or 4; default: the model card's, 4 for the
/// shipped model) is how many views of each scan the network reads (the scan, mirrored
/// left-right, top-bottom, both), their segments averaged; `ValueError` for another number.
///
/// One estimator may be used from several threads: the network runs one scan at a time,
/// the solvers in parallel (for parallel networks, one estimator per thread).
#[pyclass(frozen, module = "binpose")]
struct Estimator {
    inner: Mutex<pipeline::Estimator>,
    model: Option<String>,
}

#[pymethods]
impl Estimator {
    #[new]
    #[pyo3(signature = (model = None, flip_views = None))]
    fn new(py: Python<'_>, model: Option<PathBuf>, flip_views: Option<u8>) -> PyResult<Self> {
        if let Some(v) = flip_views {
            pipeline::check_flip_views(v).map_err(|e| PyValueError::new_err(message(&e)))?;
        }
        let loaded = py.detach(|| match &model {
            Some(path) => pipeline::Estimator::load(path),
            None => pipeline::Estimator::shipped(),
        });
        let mut inner = loaded.map_err(|e| PyOSError::new_err(message(&e)))?;
        if let Some(v) = flip_views {
            inner
                .set_flip_views(v)
                .map_err(|e| PyValueError::new_err(message(&e)))?;
        }
        Ok(Self {
            inner: Mutex::new(inner),
            model: model.map(|p| p.display().to_string()),
        })
    }

    /// Estimates the pose of the bin in `xyz`, an `(H, W, 3)` float32 or float64 array of
    /// camera-frame X, Y, Z in mm (missing points 0 or NaN; any strides). `bin_height` is the
    /// bin's outer height in mm; `bin_top` its outer `(length, width)` in mm when known
    /// (otherwise measured on the scan). `solver`: `"refined"` (default; the pose refined on
    /// the scan's points), `"robust"` or `"paper"`; when it fails the next one down gives the
    /// pose (see `Prediction.solver` and `Prediction.note`).
    ///
    /// Raises `ValueError` for a wrong array, an implausible bin size or a scan with too few
    /// valid points, with the message the CLI prints.
    #[pyo3(signature = (xyz, bin_height, bin_top = None, solver = "refined"))]
    fn predict(
        &self,
        py: Python<'_>,
        xyz: &Bound<'_, PyAny>,
        bin_height: f64,
        bin_top: Option<(f64, f64)>,
        solver: &str,
    ) -> PyResult<Prediction> {
        let solver = solver_kind(solver)?;
        let size = BinSize::new(bin_height, bin_top.map(|(l, w)| [l, w])).map_err(value_error)?;
        let cloud = array_to_cloud(xyz)?;
        let report = py
            .detach(|| -> anyhow::Result<Report> {
                let dets = {
                    let mut est = self
                        .inner
                        .lock()
                        .map_err(|_| anyhow::anyhow!("the estimator failed in another thread"))?;
                    est.detect(&cloud)?
                };
                let e = pipeline::solve_with_fallback(&dets, &size, solver, &cloud)
                    .map_err(|e| e.context("pose"))?;
                Ok(Report::new(None, &dets, &e, &size))
            })
            .map_err(value_error)?;
        Ok(Prediction { report })
    }

    /// The model path given, or None for the shipped model.
    #[getter]
    fn model(&self) -> Option<String> {
        self.model.clone()
    }

    fn __repr__(&self) -> String {
        match &self.model {
            Some(m) => format!("Estimator({m:?})"),
            None => "Estimator()".to_string(),
        }
    }
}

/// A bin pose with the segments it came from and how well it fits the scan.
#[pyclass(frozen, module = "binpose")]
struct Prediction {
    report: Report,
}

#[pymethods]
impl Prediction {
    /// The 4 x 4 bin -> camera transform (float64, mm).
    #[getter]
    fn transform<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.report.transform)
    }

    /// The bin's centre in the camera frame, mm, shape (3,).
    #[getter]
    fn translation_mm<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        Array1::from(self.report.translation_mm.to_vec()).into_pyarray(py)
    }

    /// The rotation bin -> camera as a unit quaternion (w, x, y, z), shape (4,).
    #[getter]
    fn quaternion_wxyz<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        Array1::from(self.report.quaternion_wxyz.to_vec()).into_pyarray(py)
    }

    /// The network's segments, best first: (N, 6) rows [x1, y1, z1, x2, y2, z2], mm.
    #[getter]
    fn segments<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let flat: Vec<f64> = self
            .report
            .segments
            .iter()
            .flat_map(|s| s.p1_mm.into_iter().chain(s.p2_mm))
            .collect();
        Array2::from_shape_vec((self.report.segments.len(), 6), flat)
            .unwrap_or_else(|_| Array2::zeros((0, 6)))
            .into_pyarray(py)
    }

    /// The segments' line probabilities, shape (N,).
    #[getter]
    fn scores<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let s: Vec<f64> = self.report.segments.iter().map(|s| s.score).collect();
        Array1::from(s).into_pyarray(py)
    }

    /// The solver that gave the pose: "refined", "robust" or "paper".
    #[getter]
    fn solver(&self) -> &'static str {
        self.report.solver
    }

    /// The solver's residual, mm.
    #[getter]
    fn residual_mm(&self) -> f64 {
        self.report.residual_mm
    }

    /// Whether the rim's fit to the scan passes the reliability thresholds; a pose that is
    /// not reliable may be far off and should not go to a robot unchecked.
    #[getter]
    fn reliable(&self) -> bool {
        self.report.reliable
    }

    /// The rim's fit score in [0, 1], or None when the top size is unknown.
    #[getter]
    fn fit_score(&self) -> Option<f64> {
        self.report.fit.map(|f| f.score)
    }

    /// The fraction of the rim's outline covered by scan points, or None.
    #[getter]
    fn fit_coverage(&self) -> Option<f64> {
        self.report.fit.map(|f| f.coverage)
    }

    /// The (length, width) of the bin's top the pose used, mm, or None.
    #[getter]
    fn top_mm(&self) -> Option<(f64, f64)> {
        self.report.top_mm.map(|[l, w]| (l, w))
    }

    /// Where `top_mm` came from: "given", "scan", "segments" or "unknown".
    #[getter]
    fn top_source(&self) -> &'static str {
        self.report.top_source.kind()
    }

    /// Height (mm) of the posed bin's lowest bottom corner above the support the scan shows
    /// beside it, or None when none is seen; more than 5 mm below 0, the pose is not reliable.
    #[getter]
    fn support_mm(&self) -> Option<f64> {
        self.report.support_mm
    }

    /// The scan's depth noise on the posed rim, mm (one standard deviation), or None when the
    /// top size is unknown or too few rim points lie on the grid.
    #[getter]
    fn noise_mm(&self) -> Option<f64> {
        self.report.noise_mm
    }

    /// The fraction of the posed outline inside the scan's frame, or None when the top size
    /// is unknown or the scan's grid is not one camera's image.
    #[getter]
    fn in_view(&self) -> Option<f64> {
        self.report.in_view
    }

    /// The score `reliable` compares with 0.7 (the fit score with its scale widened to three
    /// times `noise_mm`, at most 12 mm, where that exceeds 3 mm and, with at least half the
    /// outline in the frame and that part covered at least 0.8, its coverage counted over
    /// that part), or None when the top size is unknown.
    #[getter]
    fn reliability_score(&self) -> Option<f64> {
        self.report.reliability_score
    }

    /// A warning about the estimate, or None.
    #[getter]
    fn note(&self) -> Option<String> {
        self.report.note.clone()
    }

    /// Everything as a dict of plain Python values: the same keys and values as the JSON of
    /// `binpose predict --json` (without `scan`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.report)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    fn __repr__(&self) -> String {
        let [x, y, z] = self.report.translation_mm;
        format!(
            "Prediction(translation_mm=[{x:.1}, {y:.1}, {z:.1}], solver={:?}, reliable={})",
            self.report.solver,
            if self.report.reliable {
                "True"
            } else {
                "False"
            }
        )
    }
}

/// binpose: the 6DoF pose of an industrial bin from a structured point cloud.
#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // One element-wise math thread, as the CLI.
    linedet3d::parallel::configure_threads();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(read_scan, m)?)?;
    m.add_function(wrap_pyfunction!(pose_from_segments, m)?)?;
    m.add_class::<Estimator>()?;
    m.add_class::<Prediction>()?;
    Ok(())
}
