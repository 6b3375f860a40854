"""The Python package against the CLI: same poses, same errors, safe from several threads."""

import json
import math
import subprocess
import threading

import numpy as np
import pytest

import binpose


def cli_predict(cli, tmp_path, scan, height, top=None, solver="refined", flip_views=None):
    out = tmp_path / "p.json"
    args = [cli, "predict", str(scan), "--bin-height", repr(height), "--solver", solver]
    if top is not None:
        args += ["--bin-top", repr(top[0]), repr(top[1])]
    if flip_views is not None:
        args += ["--flip-views", str(flip_views)]
    args += ["--json", str(out)]
    subprocess.run(args, check=True, capture_output=True)
    d = json.loads(out.read_text())
    d.pop("scan")
    return d


def cli_error(cli, *args):
    r = subprocess.run([cli, *map(str, args)], capture_output=True, text=True)
    assert r.returncode != 0
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("binpose: error: ")
    return line[len("binpose: error: "):]


def assert_same(a, b, path="$"):
    """Equal structure, strings and flags; numbers to 1e-9 relative (the same code on the same
    machine gives the same bits, but the CLI may be another build profile)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys {a.keys()} vs {b}"
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: {a} vs {b}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, bool) or a is None or isinstance(a, str):
        assert a == b, f"{path}: {a!r} vs {b!r}"
    else:
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9), f"{path}: {a} vs {b}"


@pytest.fixture(scope="module")
def est():
    return binpose.Estimator()


def test_read_scan_shape_and_missing_points(scans):
    xyz = binpose.read_scan(scans[0]["path"])
    assert xyz.dtype == np.float32 and xyz.ndim == 3 and xyz.shape[2] == 3
    assert xyz.shape[:2] == (386, 516)
    assert np.isfinite(xyz).all(), "missing points are 0, never NaN"
    valid = (xyz != 0).any(axis=2).sum()
    assert 1000 < valid < xyz.shape[0] * xyz.shape[1]


@pytest.mark.parametrize("with_top", [True, False], ids=["full-size", "height-only"])
def test_predict_equals_cli_json(cli, tmp_path, scans, est, with_top):
    for s in scans:
        top = s["bin_top"] if with_top else None
        want = cli_predict(cli, tmp_path, s["path"], s["bin_height"], top)
        p = est.predict(binpose.read_scan(s["path"]), s["bin_height"], bin_top=top)
        got = p.to_dict()
        assert_same(got, want)
        # the typed accessors say the same as the dict
        assert p.transform.shape == (4, 4) and p.transform.dtype == np.float64
        np.testing.assert_allclose(p.transform, np.array(want["transform"]), rtol=1e-9)
        np.testing.assert_allclose(p.translation_mm, want["translation_mm"], rtol=1e-9)
        np.testing.assert_allclose(p.quaternion_wxyz, want["quaternion_wxyz"], rtol=1e-9)
        assert p.segments.shape == (len(want["segments"]), 6)
        np.testing.assert_allclose(
            p.segments[0], want["segments"][0]["p1_mm"] + want["segments"][0]["p2_mm"]
        )
        assert list(p.scores) == pytest.approx([x["score"] for x in want["segments"]])
        assert p.solver == want["solver"] and p.reliable == want["reliable"]
        assert p.residual_mm == pytest.approx(want["residual_mm"])
        assert p.top_source == want["top_source"]["kind"]
        assert p.support_mm == (None if want["support_mm"] is None else pytest.approx(want["support_mm"]))
        assert p.noise_mm == (None if want["noise_mm"] is None else pytest.approx(want["noise_mm"]))
        assert p.in_view == (None if want["in_view"] is None else pytest.approx(want["in_view"]))
        assert p.reliability_score == (
            None if want["reliability_score"] is None else pytest.approx(want["reliability_score"])
        )
        if with_top:
            assert p.top_mm == pytest.approx(sorted(top, reverse=True))


def test_paper_and_robust_solvers_equal_cli(cli, tmp_path, scans, est):
    s = scans[1]
    xyz = binpose.read_scan(s["path"])
    for solver in ("paper", "robust"):
        want = cli_predict(cli, tmp_path, s["path"], s["bin_height"], s["bin_top"], solver)
        got = est.predict(xyz, s["bin_height"], bin_top=s["bin_top"], solver=solver).to_dict()
        assert_same(got, want)


def test_flip_views_equal_the_cli_and_bad_counts_raise(cli, tmp_path, scans):
    s = scans[0]
    xyz = binpose.read_scan(s["path"])
    one = binpose.Estimator(flip_views=1)
    want = cli_predict(cli, tmp_path, s["path"], s["bin_height"], s["bin_top"], "paper", 1)
    got = one.predict(xyz, s["bin_height"], bin_top=s["bin_top"], solver="paper").to_dict()
    assert_same(got, want)
    four = binpose.Estimator().predict(xyz, s["bin_height"], bin_top=s["bin_top"], solver="paper")
    assert four.to_dict()["segments"] != got["segments"], "the shipped card reads 4 views"
    for bad in (0, 3, 5):
        with pytest.raises(ValueError, match="1, 2 or 4"):
            binpose.Estimator(flip_views=bad)


def test_layouts_and_dtypes_give_the_same_pose(scans, est):
    s = scans[2]
    xyz = binpose.read_scan(s["path"])
    base = est.predict(xyz, s["bin_height"], bin_top=s["bin_top"]).transform
    variants = {
        "fortran": np.asfortranarray(xyz),
        "float64": xyz.astype(np.float64),
        "strided view": np.repeat(xyz, 2, axis=1)[:, ::2],
        "channel view": np.moveaxis(np.ascontiguousarray(np.moveaxis(xyz, 2, 0)), 0, 2),
        "nan for missing": np.where((xyz == 0).all(axis=2, keepdims=True), np.nan, xyz),
    }
    assert not variants["channel view"].flags.c_contiguous
    assert not variants["strided view"].flags.c_contiguous
    for name, v in variants.items():
        t = est.predict(v, s["bin_height"], bin_top=s["bin_top"]).transform
        np.testing.assert_array_equal(t, base, err_msg=name)


def test_pose_from_segments_equals_the_paper_solver(scans, est):
    s = scans[0]
    p = est.predict(binpose.read_scan(s["path"]), s["bin_height"], solver="paper")
    t = binpose.pose_from_segments(p.segments, p.scores, s["bin_height"])
    assert t.shape == (4, 4) and t.dtype == np.float64
    np.testing.assert_allclose(t, p.transform, rtol=1e-12, atol=1e-9)
    # plain lists and float32 work too
    t2 = binpose.pose_from_segments(
        p.segments.astype(np.float32).tolist(), list(p.scores), s["bin_height"], solver="robust",
        bin_top=s["bin_top"],
    )
    assert np.linalg.norm(t2[:3, 3] - p.transform[:3, 3]) < 100.0
    with pytest.raises(ValueError, match="refined solver needs the scan"):
        binpose.pose_from_segments(p.segments, p.scores, s["bin_height"], solver="refined")
    with pytest.raises(ValueError):
        binpose.pose_from_segments([[0, 0, 0, 0, 0, 0]], [1.0], s["bin_height"])


def test_four_threads_predict_at_once(scans, est):
    jobs = [scans[i % len(scans)] for i in range(8)]
    xyzs = {str(s["path"]): binpose.read_scan(s["path"]) for s in scans}
    want = {
        str(s["path"]): est.predict(xyzs[str(s["path"])], s["bin_height"], bin_top=s["bin_top"]).transform
        for s in scans
    }
    results, errors = [], []

    def work(chunk):
        try:
            for s in chunk:
                key = str(s["path"])
                t = est.predict(xyzs[key], s["bin_height"], bin_top=s["bin_top"]).transform
                results.append((key, t))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(jobs[i::4],)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(results) == len(jobs)
    for key, t in results:
        np.testing.assert_array_equal(t, want[key])


def test_the_lock_is_released_while_predicting(scans, est):
    s = scans[0]
    xyz = binpose.read_scan(s["path"])
    done = threading.Event()
    ticks = [0]

    def count():
        while not done.is_set():
            ticks[0] += 1

    counter = threading.Thread(target=count)
    counter.start()
    try:
        before = ticks[0]
        est.predict(xyz, s["bin_height"], bin_top=s["bin_top"])
        during = ticks[0] - before
    finally:
        done.set()
        counter.join()
    # with the lock held for the whole call the counter could not have run meanwhile
    assert during > 1000


def test_bad_arrays_raise_value_error(scans, est):
    h = scans[0]["bin_height"]
    bad = {
        "four channels": np.zeros((10, 10, 4), np.float32),
        "two dimensions": np.zeros((10, 3), np.float32),
        "integers": np.zeros((10, 10, 3), np.int64),
        "a list": [[[0.0, 0.0, 0.0]]],
        "empty": np.zeros((0, 0, 3), np.float32),
    }
    for name, xyz in bad.items():
        with pytest.raises(ValueError, match=r"xyz|valid point|at least"):
            est.predict(xyz, h)
    # 10^10 points in a view of 12 bytes: refused before anything is copied
    huge = np.broadcast_to(np.ones(3, np.float32), (100_000, 100_000, 3))
    with pytest.raises(ValueError, match="xyz"):
        est.predict(huge, h)
    with pytest.raises(ValueError, match="no valid points in front of the camera"):
        est.predict(np.full((40, 50, 3), np.nan, np.float32), h)
    with pytest.raises(ValueError, match="no valid points in front of the camera"):
        est.predict(np.zeros((40, 50, 3), np.float64), h)
    behind = binpose.read_scan(scans[0]["path"]).copy()
    behind[..., 2] *= -1
    with pytest.raises(ValueError, match="in front of the camera"):
        est.predict(behind, h)
    one = np.zeros((40, 50, 3), np.float32)
    one[3, 4] = (10.0, 20.0, 900.0)
    with pytest.raises(ValueError, match="1 valid point"):
        est.predict(one, h)


def test_bad_sizes_and_solvers_raise_with_the_cli_message(cli, scans, est):
    s = scans[0]
    xyz = binpose.read_scan(s["path"])
    for height, top in [(-1.0, None), (1e20, None), (200.0, (1e20, 1e20)), (200.0, (0.0, 300.0))]:
        with pytest.raises(ValueError) as py_err:
            est.predict(xyz, height, bin_top=top)
        extra = ["--bin-top", *map(repr, top)] if top else []
        msg = cli_error(cli, "predict", s["path"], f"--bin-height={height!r}", *extra)
        assert msg.endswith(str(py_err.value)), (msg, str(py_err.value))
    with pytest.raises(ValueError, match="solver must be"):
        est.predict(xyz, s["bin_height"], solver="magic")


def test_bad_files_raise_with_the_cli_message(cli, tmp_path, scans):
    missing = tmp_path / "missing.exr"
    with pytest.raises(OSError) as e:
        binpose.read_scan(missing)
    assert cli_error(cli, "predict", missing, "--bin-height", "200") == str(e.value)

    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"v/1\x01" + b"\x00" * 64)
    with pytest.raises(ValueError) as e:
        binpose.read_scan(garbage)
    assert cli_error(cli, "predict", garbage, "--bin-height", "200") == str(e.value)

    truncated = tmp_path / "truncated.exr"
    truncated.write_bytes(scans[0]["path"].read_bytes()[:5000])
    with pytest.raises(ValueError) as e:
        binpose.read_scan(truncated)
    assert cli_error(cli, "predict", truncated, "--bin-height", "200") == str(e.value)

    with pytest.raises(OSError, match="not a regular file"):
        binpose.read_scan(tmp_path)


def test_bad_models_raise_os_error(tmp_path):
    with pytest.raises(OSError, match="no such model"):
        binpose.Estimator(tmp_path / "nothing")
    (tmp_path / "model.json").write_text("{not json")
    (tmp_path / "model.safetensors").write_bytes(b"\x00" * 16)
    with pytest.raises(OSError, match="model card"):
        binpose.Estimator(tmp_path)


def test_repository_model_equals_the_built_in_one(scans, est):
    from conftest import ROOT

    s = scans[0]
    xyz = binpose.read_scan(s["path"])
    on_disk = binpose.Estimator(ROOT / "fixtures" / "models" / "letr3d-cpu")
    assert on_disk.model.endswith("letr3d-cpu") and est.model is None
    a = on_disk.predict(xyz, s["bin_height"]).to_dict()
    b = est.predict(xyz, s["bin_height"]).to_dict()
    assert a == b


def test_the_stub_names_what_the_module_has():
    import pathlib
    import re

    stub = (pathlib.Path(binpose.__file__).parent / "_native.pyi").read_text()
    for name in re.findall(r"^(?:def|class) (\w+)", stub, re.M):
        assert hasattr(binpose, name), name
    for prop in re.findall(r"def (\w+)\(self\) ->", stub):
        assert hasattr(binpose.Prediction, prop) or hasattr(binpose.Estimator, prop), prop
    assert (pathlib.Path(binpose.__file__).parent / "py.typed").exists()
