"""ONNX export: parity with PyTorch (fixed, random, edge inputs), bad files, the export command, runtime."""
import warnings

import numpy as np
import onnx
import pytest
import torch

from facelight_torch.errors import ModelFileError
from facelight_torch.light.estimator import EstimatorSettings
from facelight_torch.light.model import FaceLightModel, default_model_path

warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.fixture(scope="module")
def small_model():
    base = FaceLightModel.load(default_model_path())
    keep = np.arange(0, base.num_points, 10)  # J = 80
    s = EstimatorSettings(**{**base.settings.__dict__, "directions": 128})
    return FaceLightModel(base.positions.subset(keep), base.T[keep], s, base.gamma, base.footprint,
                          {"name": "small"}, None, base.eye_per_spread)


@pytest.fixture(scope="module")
def small_onnx(small_model):
    from export.wrapper import export_estimator_bytes

    return export_estimator_bytes(small_model)


def _session(b):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(b, so, providers=["CPUExecutionProvider"])


def test_parity_fixed_random_and_edge_inputs(small_model, small_onnx):
    from export.cli import check_cases, check_estimator

    cases = check_cases(small_model, np.random.default_rng(3), n_random=8, yale=False)
    worst = check_estimator(small_onnx, small_model, cases)  # raises on > 1e-4 relative or status mismatch
    # usable frames through both branches of the graph's If (every position valid / some missing)
    assert worst.pop("all_valid") >= 1 and worst.pop("missing") >= 1
    assert all(v <= 1e-4 for v in worst.values())


def test_nan_and_outside_points_give_finite_zero_confidence(small_model, small_onnx):
    from export.wrapper import export_module

    sess = _session(small_onnx)
    est = export_module(small_model)
    J = small_model.num_points
    img = np.random.default_rng(0).integers(50, 200, (50, 40, 3), dtype=np.uint8)
    for pts in (np.full((J, 2), np.nan, np.float32), np.full((J, 2), -5.0, np.float32),
                np.full((J, 2), np.inf, np.float32)):
        o = sess.run(None, {"image": img, "points": pts})
        with torch.inference_mode():
            t = est(torch.from_numpy(img), torch.from_numpy(pts))
        for v in o:
            assert np.isfinite(v).all()
        names = [x.name for x in sess.get_outputs()]
        r = dict(zip(names, o))
        assert r["confidence"][0] == 0 and r["status"][0] == 1 and not r["sh"].any()
        assert float(t["confidence"][0]) == 0 and int(t["status"][0]) == 1
    # partly NaN: still finite, still usable
    pts = (np.random.default_rng(1).random((J, 2)) * [39, 49]).astype(np.float32)
    pts[:5] = np.nan
    r = dict(zip([x.name for x in sess.get_outputs()], sess.run(None, {"image": img, "points": pts})))
    assert all(np.isfinite(v).all() for v in r.values()) and r["status"][0] == 0


def test_bad_files_raise_model_file_error(tmp_path, small_model, small_onnx):
    from export.runtime import OnnxLightModel

    good = tmp_path / "good.onnx"
    good.write_bytes(small_onnx)
    m = OnnxLightModel.load(good)
    assert m.num_points == small_model.num_points and m.degree == 4 and m.meta["name"] == "small"
    cases = {"corrupt.onnx": b"\x00garbage" * 100, "truncated.onnx": small_onnx[: len(small_onnx) // 2],
             "empty.onnx": b""}
    proto = onnx.load_from_string(small_onnx)
    for key, value, fname in (("format_version", "99", "version.onnx"), ("num_points", "81", "wrong_j.onnx"),
                              ("positions", "{not json", "meta.onnx")):
        p2 = onnx.load_from_string(small_onnx)
        for e in p2.metadata_props:
            if e.key == key:
                e.value = value
        cases[fname] = p2.SerializeToString()
    p3 = onnx.load_from_string(small_onnx)
    del p3.metadata_props[:]
    cases["no_meta.onnx"] = p3.SerializeToString()
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ModelFileError, match=name):
            OnnxLightModel.load(p)
    with pytest.raises(ModelFileError, match="missing.onnx"):
        OnnxLightModel.load(tmp_path / "missing.onnx")
    # the good file's metadata carries the model's sample positions exactly (the ONNX model samples where the npz does)
    assert m.positions.frame == small_model.positions.frame
    np.testing.assert_array_equal(m.positions.triangles, small_model.positions.triangles)
    np.testing.assert_allclose(m.positions.barycentric, small_model.positions.barycentric, rtol=1e-6)
    assert {e.key for e in proto.metadata_props} >= {"num_points", "sh_degree", "positions", "settings"}


def test_runtime_estimate_image_matches_torch(small_model, small_onnx, tmp_path):
    from export.runtime import OnnxLightModel
    from export.wrapper import export_module

    p = tmp_path / "m.onnx"
    p.write_bytes(small_onnx)
    m = OnnxLightModel.load(p, threads=1, optimization="basic")
    from facelight_torch.paths import DATA_DIR

    lm2 = np.load(DATA_DIR / "facemesh_template.npz")["points"][:, :2].astype(np.float64)  # (468, 2) mm, head frame
    lm2[:, 1] *= -1  # y up (head frame) -> image rows down
    lm2 = (lm2 - lm2.min(0)) / np.ptp(lm2, 0).max() * 120 + 20
    grey = np.random.default_rng(2).integers(60, 200, (180, 170), dtype=np.uint8)
    r = m.estimate_image(grey, lm2)
    est = export_module(small_model)
    with torch.inference_mode():
        t = est(torch.from_numpy(np.repeat(grey[:, :, None], 3, 2)), torch.from_numpy(m.points(lm2)))
    assert r.usable == (int(t["status"][0]) == 0)
    # the graph's direction, or the model's directionless direction where the graph's light is nearly all ambient
    # (this random-noise face is: light.core.with_directionless_prior; the numpy model reports the same)
    from facelight_torch.light.core import DIRECTIONLESS_SHARE, ambient_share

    want = t["direction"].numpy()
    prior = small_model.settings.directionless_direction
    if prior is not None and ambient_share(float(t["ambient"][0]), float(t["intensity"][0])) >= DIRECTIONLESS_SHARE:
        want = np.asarray(prior) / np.linalg.norm(prior)
    assert np.allclose(r.direction, want, atol=1e-4)
    ref = small_model.estimate_image(grey, lm2)  # the numpy estimator
    assert np.allclose(r.direction, ref.direction, atol=1e-3)
    # ``ambient`` means the same in both: band 0 of the luminance light (so the share and has_direction agree)
    assert np.isclose(r.ambient, ref.ambient, rtol=1e-3, atol=1e-6), (r.ambient, ref.ambient)
    assert abs(r.ambient_share - ref.ambient_share) < 1e-3 and r.has_direction == ref.has_direction
    assert r.sh.shape == (1, 25)
    assert not m.estimate_image(grey, None).usable


def test_fast_graph_with_a_gamma_table_matches_torch(small_model):
    """A model with gamma != 1 samples through the 256-entry table (a Gather in the graph, not a Cast): the
    export check (ONNX against the PyTorch module on fixed, random and edge inputs) passes."""
    from export.cli import check_cases, check_estimator
    from export.wrapper import export_estimator_bytes

    m = FaceLightModel(small_model.positions, small_model.T, small_model.settings, 2.2, small_model.footprint,
                       {"name": "gamma"}, None, small_model.eye_per_spread)
    worst = check_estimator(export_estimator_bytes(m), m, check_cases(m, np.random.default_rng(4), yale=False))
    assert worst["sh"] < 1e-4


def test_runtime_reads_each_call_s_image_and_points(small_model, small_onnx, tmp_path):
    """OnnxLightModel.run binds the image once per array and the points to its own buffer: a frame changed in
    place, another array and new points all give the fresh session.run result of that call's inputs."""
    from export.runtime import OnnxLightModel

    p = tmp_path / "m.onnx"
    p.write_bytes(small_onnx)
    m = OnnxLightModel.load(p, threads=1)
    sess = _session(small_onnx)
    rng = np.random.default_rng(5)
    img = rng.integers(40, 220, (120, 100, 3), dtype=np.uint8)
    pts = (rng.random((small_model.num_points, 2)) * [90, 110] + 5).astype(np.float32)

    def want(im, pp):
        return dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": im, "points": pp})))

    first = m.run(img, pts)
    img[:] = np.clip(img.astype(np.int16) // 2 + 3, 0, 255).astype(np.uint8)  # the same array, changed in place
    pts2 = pts + np.float32(1.5)
    calls = ((img, pts), (img, pts2), (img.copy(), pts), (img.copy()[:, ::-1], pts), (img[:, :, ::-1], pts2),
             (img, pts))
    for im, pp in calls:
        got, ref = m.run(im, pp), want(np.ascontiguousarray(im), pp)
        for k in ref:
            assert np.array_equal(got[k], ref[k]), k
    assert not np.array_equal(first["sh"], m.run(img, pts)["sh"])
    out = m.run(img, pts, copy=False)
    assert out["sh"] is m.run(img, pts2, copy=False)["sh"]  # the preallocated buffers


def test_export_command_writes_checked_file(tmp_path, small_model, monkeypatch):
    from facelight_torch.cli import main
    from facelight_torch.errors import FacelightError
    from export import cli as ecli
    from export.runtime import OnnxLightModel

    src = tmp_path / "small.npz"
    small_model.save(src)
    out = tmp_path / "out" / "small.onnx"
    assert main(["export", "--model", str(src), "--out", str(out), "--no-yale", "--quiet"]) == 0
    assert out.is_file() and (tmp_path / "out" / "small_shading.onnx").is_file()
    assert OnnxLightModel.load(out).num_points == small_model.num_points

    def fail(*a, **k):
        raise FacelightError("forced mismatch")

    monkeypatch.setattr(ecli, "check_estimator", fail)
    out2 = tmp_path / "out2" / "bad.onnx"
    assert main(["export", "--model", str(src), "--out", str(out2), "--no-yale", "--quiet"]) == 2
    assert not out2.exists()
    left = list((tmp_path / "out2").glob("*")) if (tmp_path / "out2").exists() else []
    assert left == []  # no temporary files either


def test_shading_graph_parity():
    from export.cli import check_shading
    from export.wrapper import export_shading_bytes

    assert check_shading(export_shading_bytes(2), 2, np.random.default_rng(0)) <= 1e-4


def test_torch_matches_numpy_on_yale(yale_dir):
    from export.wrapper import export_module
    from facelight_torch.light.core import angle_deg
    from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks

    m = FaceLightModel.load(default_model_path()).with_settings(landmark_pull=False)  # one pass, as the graph
    est = export_module(m)
    ds = load_yale(yale_dir, ["yaleB02"])
    lm = subject_landmarks(ds, detect_landmarks(ds, progress=False))
    angles = []
    for i, im in enumerate(ds.images[::4]):
        j = i * 4
        if not np.isfinite(lm[j]).all():
            continue
        r = m.estimate_image(im.image, lm[j])
        with torch.inference_mode():
            o = est(torch.from_numpy(np.repeat(im.image[:, :, None], 3, 2)),
                    torch.from_numpy(m.points(lm[j]).astype(np.float32)))
        assert r.usable == (int(o["status"][0]) == 0)
        if r.usable:
            angles.append(float(angle_deg(o["direction"].double().numpy(), r.direction)))
            assert abs(float(o["confidence"][0]) - r.confidence) < 0.01
    a = np.array(angles)
    assert len(a) > 5 and np.median(a) < 0.1 and (a < 2).mean() >= 0.9


def test_fast_single_graph_matches_the_traced_estimator(small_model, small_onnx):
    """The node-by-node graph (FastSingleEstimator's precomputed terms, exact downdate for missing rows) gives the
    estimate of the general torch estimator (grids searched with the full metric G), an independent code path."""
    import onnxruntime as ort

    from export.cli import check_cases
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    ref = TorchLightEstimator.from_model(small_model, torch.float64).eval()
    sess = ort.InferenceSession(small_onnx, providers=["CPUExecutionProvider"])
    assert len(onnx.load_from_string(small_onnx).graph.node) < 300
    names = [o.name for o in sess.get_outputs()]
    for name, img, pts in check_cases(small_model, np.random.default_rng(3), yale=False):
        got = dict(zip(names, sess.run(None, {"image": img, "points": pts})))
        with torch.inference_mode():
            want = {k: v.numpy() for k, v in ref(torch.from_numpy(img), torch.from_numpy(pts)).items()}
        assert np.array_equal(got["status"], want["status"]), name
        scale = max(np.abs(want["sh"]).max(), 1e-2)
        assert np.abs(got["sh"] - want["sh"]).max() <= 1e-4 * scale, name
        assert np.allclose(got["direction"], want["direction"], atol=1e-5), name
        assert abs(float(got["confidence"][0]) - float(want["confidence"][0])) < 1e-4, name


def test_auto_graph_matches_numpy_auto_including_switches_and_missing_points(small_model, small_onnx):
    """solver auto (broad rule): the graph's broad step (an If after the single light, Newton-Schulz for the
    downdated metric) against the numpy LightEstimator's auto on the same samples: sh, rms, confidence, status and
    the choice; the check set holds frames where the broad light wins, with and without missing points."""
    import onnxruntime as ort

    from export.cli import check_auto, check_cases
    from export.wrapper import export_estimator_bytes

    auto = small_model.with_settings(solver="auto")
    b = export_estimator_bytes(auto)
    sess = ort.InferenceSession(b, providers=["CPUExecutionProvider"])
    assert "choice" in [o.name for o in sess.get_outputs()]
    assert "choice" not in [o.name for o in _session(small_onnx).get_outputs()]  # single: the graph as before
    rng = np.random.default_rng(4)
    cases = check_cases(auto, rng, n_random=8, yale=False, n_broad=8)
    for name, img, pts in list(cases):  # every usable case again with 10 % and 60 % of its points missing
        for frac in (0.1, 0.6):
            p = pts.copy()
            p[rng.random(len(p)) < frac] = np.nan
            cases.append((f"{name}-missing{frac}", img, p))
    worst = check_auto(b, auto, cases)  # raises on > 1e-4 relative, a status or a choice mismatch
    assert worst["switched"] >= 3
    assert "sh_single" in worst and "confidence_single" in worst  # compared on the switched cases
    assert all(v <= 1e-4 for k, v in worst.items() if k not in ("switched", "numpy_single_differs"))
    switched_missing = [n for n, img, p in cases if np.isnan(p).any()
                        and sess.run(["choice"], {"image": img, "points": p})[0][0] == 1]
    assert switched_missing, "no frame with missing points took the broad light"


def test_auto_graph_gate_uses_the_band0_ambient_share(small_model):
    """The If's gate is numpy's ambient share 1 - Y00 s / E_0 (E_0 = a + Y00 s, band 0 of the luminance light):
    with both share thresholds raised to 0.78, frames just above it must switch in the graph as in numpy (a share
    from the amplitude a alone, 1 - Y00 s / a, is lower and would keep them single)."""
    from export.cli import check_auto, check_cases
    from export.wrapper import export_estimator_bytes
    from facelight_torch.light.core import Y00

    auto = small_model.with_settings(solver="auto", choice_broad_share=0.78, choice_broad2_share=0.78)
    b = export_estimator_bytes(auto)
    cases = check_cases(auto, np.random.default_rng(4), n_random=8, yale=False, n_broad=8)
    check_auto(b, auto, cases)
    sess = _session(b)
    window = []
    for name, img, pts in cases:
        o = dict(zip([x.name for x in sess.get_outputs()], sess.run(None, {"image": img, "points": pts})))
        s = float(o["intensity"][0])
        a = float(o["ambient"][0]) - Y00 * s  # the output is band 0, E_0 = a + Y00 s: the amplitude a alone
        if o["choice"][0] and a > 0 and 1 - Y00 * s / a < 0.78:
            window.append(name)
    assert window, "no switched frame between the two share definitions: the gate is not tested"


def test_auto_runtime_carries_the_single_light(small_model, small_onnx, tmp_path):
    """An auto graph's ``sh_single`` / ``confidence_single`` (the single light beside the broad one) equal the single
    graph's ``sh`` / ``confidence`` on the same input; the runtime puts them in ``Estimate.single`` where the broad
    light was taken (the video loop's BroadGate falls back to it), and None elsewhere."""
    from export.cli import check_cases
    from export.runtime import OnnxLightModel
    from export.wrapper import export_estimator_bytes

    auto = small_model.with_settings(solver="auto")
    p = tmp_path / "auto.onnx"
    p.write_bytes(export_estimator_bytes(auto))
    m = OnnxLightModel.load(p, threads=1)
    one = _session(small_onnx)
    names = [o.name for o in one.get_outputs()]
    lm = np.zeros((468, 2))
    seen = {0: 0, 1: 0}
    for name, img, pts in check_cases(auto, np.random.default_rng(4), n_random=8, yale=False, n_broad=8):
        o = m.run(img, pts)
        want = dict(zip(names, one.run(None, {"image": img, "points": pts})))
        if int(o["status"][0]) != 0:
            continue
        m.points = lambda _lm, pts=pts: pts.copy()  # the case's own points for estimate_image
        e = m.estimate_image(img, lm)
        ch = int(o["choice"][0])
        seen[ch] += 1
        if not ch:
            assert e.single is None and e.model == "single", name
            continue
        scale = max(np.abs(want["sh"]).max(), 1e-2)
        assert np.abs(o["sh_single"] - want["sh"]).max() <= 1e-4 * scale, name
        assert abs(float(o["confidence_single"][0]) - float(want["confidence"][0])) < 1e-4, name
        assert e.model != "single" and e.single is not None and e.single.model == "single", name
        np.testing.assert_allclose(e.single.sh, o["sh_single"].astype(np.float64), rtol=0, atol=0)
        assert not np.allclose(e.single.sh, e.sh), name
    assert seen[0] and seen[1], seen


def test_auto_graph_removes_the_lobe_offset(small_model):
    """With ``lobe_offset`` the auto graph's broad light is the numpy estimator's corrected one (check_auto: sh within
    1e-4 on the switched cases) and differs from the graph without it exactly there, by the offset's band-1 term."""
    from export.cli import check_auto, check_cases
    from export.wrapper import export_estimator_bytes

    off = [-0.07, 0.17, -0.07]
    auto0 = small_model.with_settings(solver="auto", lobe_offset=None)  # the bundled model may carry one
    auto1 = small_model.with_settings(solver="auto", lobe_offset=off)
    b0, b1 = export_estimator_bytes(auto0), export_estimator_bytes(auto1)
    cases = check_cases(auto1, np.random.default_rng(4), n_random=8, yale=False, n_broad=8)
    assert check_auto(b1, auto1, cases)["switched"] >= 3
    s0, s1 = _session(b0), _session(b1)
    for name, img, pts in cases:
        o0 = dict(zip([x.name for x in s0.get_outputs()], s0.run(None, {"image": img, "points": pts})))
        o1 = dict(zip([x.name for x in s1.get_outputs()], s1.run(None, {"image": img, "points": pts})))
        assert o0["choice"][0] == o1["choice"][0], name  # the rule runs on the uncorrected fit
        if o1["choice"][0]:
            want = o0["sh"].astype(np.float64).copy()
            want[:, 1:4] -= want[:, :1] * np.asarray(off)
            assert np.abs(o1["sh"] - want).max() <= 1e-5 * np.abs(want).max(), name
        else:
            np.testing.assert_array_equal(o1["sh"], o0["sh"])
@pytest.mark.parametrize("mode", ["none"])
def test_if_layout_variants_match_torch(small_model, monkeypatch, mode):
    """The alternative layout of the graph's If (``IF_MODE = "none"``: no If, the downdate for every frame; kept
    for re-measurement, not shipped) passes the same export check on frames of both kinds."""
    from export import fast_graph
    from export.cli import check_cases, check_estimator
    from export.wrapper import export_estimator_bytes

    monkeypatch.setattr(fast_graph, "IF_MODE", mode)
    b = export_estimator_bytes(small_model)
    has_if = any(n.op_type == "If" for n in onnx.load_from_string(b).graph.node)
    assert not has_if
    worst = check_estimator(b, small_model, check_cases(small_model, np.random.default_rng(3), n_random=8, yale=False))
    assert worst.pop("all_valid") >= 1 and worst.pop("missing") >= 1
    assert all(v <= 1e-4 for v in worst.values())


@pytest.mark.parametrize("layout", [{"BROAD_INLINE": True}, {"BROAD_IF_MODE": "metric"}])
def test_auto_graph_layout_variants_match_numpy_auto(small_model, monkeypatch, layout):
    """The auto graph's alternative layouts, kept for re-measurement and not shipped (h20a): the broad step inline
    for every frame (``BROAD_INLINE``, no If on the gate) and the metric's If (``BROAD_IF_MODE = "metric"``) give
    numpy's auto (:class:`LightEstimator`, an independent implementation) on broad, check and missing-point frames,
    with switches to the broad light among them."""
    from export import fast_graph
    from export.cli import check_auto, check_cases
    from export.wrapper import export_estimator_bytes

    for k, v in layout.items():
        monkeypatch.setattr(fast_graph, k, v)
    auto = small_model.with_settings(solver="auto")
    b = export_estimator_bytes(auto)
    n_if = sum(n.op_type == "If" for n in onnx.load_from_string(b).graph.node)
    assert n_if == (0 if layout.get("BROAD_INLINE") else 2)
    cases = check_cases(auto, np.random.default_rng(4), n_random=8, yale=False, n_broad=8)
    worst = check_auto(b, auto, cases)  # raises on > 1e-4 relative, a status or a choice mismatch
    assert worst["switched"] >= 3


def test_computed_sh_rows_match_torch_at_fine_factor_16(small_model, monkeypatch):
    """The candidates' SH rows computed in the graph from their directions (what ``fine_factor`` 64 ships; forced
    here on the default grid, which stores its SH table) pass the export check against PyTorch on frames of both
    kinds, with the direction bit for bit."""
    from export import fast_graph
    from export.cli import check_cases, check_estimator
    from export.wrapper import export_estimator_bytes

    monkeypatch.setattr(fast_graph, "SH_TABLE_MAX_BYTES", 0)
    b = export_estimator_bytes(small_model)
    dims = {tuple(t.dims) for t in onnx.load_from_string(b).graph.initializer}
    assert not any(len(d) == 2 and d[0] == 512 * 17 and d[1] > 3 for d in dims)  # no per-direction SH rows
    worst = check_estimator(b, small_model, check_cases(small_model, np.random.default_rng(4), n_random=8, yale=False))
    assert worst.pop("all_valid") >= 1 and worst.pop("missing") >= 1
    assert worst["direction"] == 0.0
    assert all(v <= 1e-4 for v in worst.values())


def test_fine_factor_64_graph_is_compact_and_matches_numpy_auto(small_model):
    """The 4x denser refinement grid (``fine_factor`` 64) in the auto graph: float64 directions whose SH rows the
    graph computes (no SH table) and uint16 candidate lists keep the bundled model's file near 1.6 MiB (a float32
    SH table: 4.0, float64: 9.3), and the graph's estimate is numpy's auto (:class:`LightEstimator`, an independent
    implementation) on broad, check and missing-point frames: sh, rms, confidence, status and the choice."""
    from export.cli import check_auto, check_cases
    from export.wrapper import export_estimator_bytes

    full = FaceLightModel.load(default_model_path()).with_settings(solver="auto", fine_factor=64)
    proto = onnx.load_from_string(export_estimator_bytes(full))
    assert proto.ByteSize() < 1.8 * 2 ** 20
    tables = {(tuple(t.dims), t.data_type) for t in proto.graph.initializer}
    assert ((512 * 65, 3), onnx.TensorProto.DOUBLE) in tables  # the directions, float64
    assert not any(len(d) == 2 and d[0] == 512 * 65 and d[1] > 3 for d, _ in tables)  # no per-direction SH rows
    auto = small_model.with_settings(solver="auto", fine_factor=64)
    b = export_estimator_bytes(auto)
    rng = np.random.default_rng(8)
    cases = check_cases(auto, rng, n_random=4, yale=False, n_broad=8)
    for name, img, pts in list(cases):
        p = pts.copy()
        p[rng.random(len(p)) < 0.1] = np.nan
        cases.append((f"{name}-missing", img, p))
    worst = check_auto(b, auto, cases)  # raises on > 1e-4 relative, a status or a choice mismatch
    assert worst["switched"] >= 3
    assert all(v <= 1e-4 for k, v in worst.items() if k not in ("switched", "numpy_single_differs"))


def test_export_of_an_onnx_model_says_what_to_give(tmp_path, capsys):
    """`facelight export --model X.onnx`: a one-line error naming the file and asking for the .npz (was: "ONNX
    models are loaded with export.OnnxLightModel", an internal class name); nothing is written."""
    from facelight_torch.cli import main

    src = tmp_path / "model.onnx"
    src.write_bytes(b"not read")
    assert main(["export", "--model", str(src), "--out", str(tmp_path / "out.onnx"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(src) in err and ".npz" in err and err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_runtime_names_bad_inputs(small_model, small_onnx, tmp_path):
    from export.runtime import OnnxLightModel
    from facelight_torch.errors import InputError

    p = tmp_path / "m.onnx"
    p.write_bytes(small_onnx)
    m = OnnxLightModel.load(p, threads=1).one_pass()
    img = np.zeros((40, 30, 3), np.uint8)
    J = small_model.num_points
    with pytest.raises(InputError, match=rf"points must be \(J, 2\) = \({J}, 2\), got \(3, 2\)"):
        m.run(img, np.zeros((3, 2), np.float32))
    with pytest.raises(InputError, match=r"image must be \(H, W\) or \(H, W, 3\), got \(40, 30, 4\)"):
        m.run(np.zeros((40, 30, 4), np.uint8), np.zeros((J, 2), np.float32))
    with pytest.raises(InputError, match=rf"visible must be \({J},\) bool, got \(2,\)"):
        m.estimate_image(img, np.zeros((468, 2)), visible=np.ones(2, bool))
