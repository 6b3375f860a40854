"""binpose: the 6DoF pose of an industrial bin from a structured point cloud.

A LeTR 3D network finds the bin's four top edges as 3D line segments in an (H, W, 3) image of
camera-frame X, Y, Z in millimetres; geometry turns them into the bin -> camera pose, refined
on the scan's own points.

    import binpose
    xyz = binpose.read_scan("scan.exr")          # (H, W, 3) float32, mm
    est = binpose.Estimator()                    # the shipped model
    p = est.predict(xyz, bin_height=200.0)       # bin_top=(length, width) when known
    print(p.transform, p.reliable)

See docs/python.md in the repository.
"""

from ._native import Estimator, Prediction, __version__, pose_from_segments, read_scan

__all__ = ["Estimator", "Prediction", "pose_from_segments", "read_scan", "__version__"]
