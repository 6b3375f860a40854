"""Type stubs of binpose's native module (see the docstrings there)."""

from os import PathLike
from typing import Any, Dict, Literal, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

Solver = Literal["paper", "robust", "refined"]
StrPath = Union[str, "PathLike[str]"]

def read_scan(path: StrPath) -> npt.NDArray[np.float32]:
    """Reads an OpenEXR or PLY scan into an (H, W, 3) float32 array of X, Y, Z in mm
    (missing points 0). Raises OSError (unreadable file) or ValueError (not a valid scan)."""

def pose_from_segments(
    segments: Union[npt.ArrayLike, Sequence[Sequence[float]]],
    scores: Union[npt.ArrayLike, Sequence[float]],
    bin_height: float,
    solver: Literal["paper", "robust"] = "paper",
    bin_top: Optional[Tuple[float, float]] = None,
) -> npt.NDArray[np.float64]:
    """The 4 x 4 bin -> camera transform (mm) from (N, 6) segments and (N,) scores.
    Raises ValueError when no pose can be solved."""

class Prediction:
    """A bin pose with the segments it came from and how well it fits the scan."""

    @property
    def transform(self) -> npt.NDArray[np.float64]:
        """4 x 4 bin -> camera transform, mm."""
    @property
    def translation_mm(self) -> npt.NDArray[np.float64]:
        """The bin's centre in the camera frame, mm, shape (3,)."""
    @property
    def quaternion_wxyz(self) -> npt.NDArray[np.float64]:
        """Rotation bin -> camera, unit quaternion (w, x, y, z), shape (4,)."""
    @property
    def segments(self) -> npt.NDArray[np.float64]:
        """The network's segments, best first, (N, 6) [x1, y1, z1, x2, y2, z2] mm."""
    @property
    def scores(self) -> npt.NDArray[np.float64]:
        """Line probability of each segment, shape (N,)."""
    @property
    def solver(self) -> Solver:
        """The solver that gave the pose."""
    @property
    def residual_mm(self) -> float:
        """The solver's residual, mm."""
    @property
    def reliable(self) -> bool:
        """Whether the rim's fit to the scan passes the reliability thresholds."""
    @property
    def fit_score(self) -> Optional[float]:
        """The rim's fit score in [0, 1] (None without a top size)."""
    @property
    def fit_coverage(self) -> Optional[float]:
        """Fraction of the rim's outline covered by scan points (None without a top size)."""
    @property
    def top_mm(self) -> Optional[Tuple[float, float]]:
        """(length, width) of the top the pose used, mm."""
    @property
    def top_source(self) -> Literal["given", "scan", "segments", "unknown"]:
        """Where top_mm came from."""
    @property
    def support_mm(self) -> Optional[float]:
        """Height of the posed bottom above the support beside the bin, mm (None: none seen)."""
    @property
    def noise_mm(self) -> Optional[float]:
        """The scan's depth noise on the posed rim, mm (None without a top size or with too few rim points on the grid)."""
    @property
    def in_view(self) -> Optional[float]:
        """The fraction of the posed outline inside the scan's frame (None: not known)."""
    @property
    def reliability_score(self) -> Optional[float]:
        """The score `reliable` compares with 0.7: fit_score at the scan's noise, over the outline in view."""
    @property
    def note(self) -> Optional[str]:
        """A warning about the estimate."""
    def to_dict(self) -> Dict[str, Any]:
        """The same keys and values as `binpose predict --json` (without "scan")."""

class Estimator:
    """A trained LeTR 3D model (the shipped one by default). Raises OSError when the model
    cannot be loaded. flip_views: 1, 2 or 4 views of each scan for the network (default: the
    model card's, 4 for the shipped model); ValueError for another number."""

    def __init__(
        self, model: Optional[StrPath] = None, flip_views: Optional[int] = None
    ) -> None: ...
    @property
    def model(self) -> Optional[str]:
        """The model path given, None for the shipped model."""
    def predict(
        self,
        xyz: npt.NDArray[Union[np.float32, np.float64]],
        bin_height: float,
        bin_top: Optional[Tuple[float, float]] = None,
        solver: Solver = "refined",
    ) -> Prediction:
        """The bin's pose in an (H, W, 3) array of X, Y, Z in mm. Raises ValueError on a
        wrong array, an implausible bin size or a scan with too few valid points."""
