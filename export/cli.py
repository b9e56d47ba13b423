"""``facelight export --model models/default.npz --out models/default.onnx [--opset N]``.

Exports the estimator graph (``--out``) and the shading graph (``--shading-out``, default ``<out>_shading.onnx``
beside it; see :mod:`export.wrapper` for both interfaces), runs both in onnxruntime and compares
them with PyTorch on fixed inputs (Yale B images when the data is present, synthetic faces, edge cases: NaN and
out-of-image points, black and saturated images) and random inputs. Every output must agree within 1e-4
relative (status exactly) before anything is written; the files are written to temporary names and renamed,
so a failed check leaves no output and exits non-zero.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from facelight_torch.atomic import atomic_path
from facelight_torch.errors import FacelightError

__all__ = ["configure_parser", "main", "export_model", "check_estimator", "check_shading", "check_cases"]

RTOL = 1e-4


def _rel(a: np.ndarray, b: np.ndarray, floor: float = 1e-2) -> float:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        return float("inf")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("inf")
    return float(np.abs(a - b).max() / max(np.abs(b).max(), floor)) if a.size else 0.0


def check_cases(model, rng: np.random.Generator, n_random: int = 6, yale: bool = True,
                n_broad: int = 0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, image uint8 (H, W, 3), points float32 (J, 2)) check inputs for a FaceLightModel (``n_broad``:
    that many :func:`broad_cases` at the end)."""
    import cv2

    J = model.num_points
    cases: list[tuple[str, np.ndarray, np.ndarray]] = []
    if yale:
        try:
            from facelight_torch.config import shared_dir
            from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks

            root = shared_dir() / "data" / "CroppedYale"
            if root.is_dir():
                ds = load_yale(root, ["yaleB01"])
                lm = subject_landmarks(ds, detect_landmarks(ds, progress=False))
                want = {(0, 0), (-50, 0), (70, 45), (110, -20), (-130, 20)}
                for i, im in enumerate(ds.images):
                    if (im.azimuth, im.elevation) in want and np.isfinite(lm[i]).all():
                        img = np.repeat(im.image[:, :, None], 3, 2)
                        cases.append((f"yale:{im.path.name}", img, model.points(lm[i]).astype(np.float32)))
        except Exception as e:  # noqa: BLE001 - data problems must not block an export; said on stderr
            print(f"warning: no Yale B check images ({e})", file=sys.stderr)
    # synthetic faces: the model's own rendering T E of random single lights, painted at the points
    from facelight_torch.light.sh import sh_basis
    import torch

    for k in range(3):
        H, W = (192, 168) if k < 2 else (240, 320)
        d = rng.standard_normal(3)
        d[2] = abs(d[2]) + 0.3
        d /= np.linalg.norm(d)
        E = 0.3 * np.eye(1, model.T.shape[1])[0] + 0.8 * sh_basis(torch.from_numpy(d), model.degree).numpy()
        I = np.clip(model.T @ E, 0, None)
        I = I / max(np.median(I), 1e-6) * 0.35
        u = rng.random((J, 2)) * 0.6 + 0.2
        pts = (u * [W - 1, H - 1]).astype(np.float32)
        img = np.full((H, W), 90, np.float32)
        xi, yi = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        img[yi, xi] = np.clip(I * 255, 0, 255)
        img = cv2.GaussianBlur(img, (0, 0), 1.0)
        col = np.stack([img * 0.8, img, img * 1.1], -1)
        cases.append((f"synthetic:{k}", np.clip(col, 0, 255).astype(np.uint8), pts))
    # random images and points (some outside, some NaN)
    for k in range(n_random):
        H, W = int(rng.integers(16, 300)), int(rng.integers(16, 300))
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        img = cv2.GaussianBlur(img, (0, 0), 3.0)
        pts = (rng.random((J, 2)) * [W * 1.1, H * 1.1] - [0.05 * W, 0.05 * H]).astype(np.float32)
        if k % 2:
            pts[rng.random(J) < 0.1] = np.nan
        cases.append((f"random:{k}", img, pts))
    # edge cases
    img = rng.integers(60, 200, (64, 64, 3), dtype=np.uint8)
    cases.append(("edge:all-nan", img, np.full((J, 2), np.nan, np.float32)))
    cases.append(("edge:outside", img, np.full((J, 2), 1e6, np.float32)))
    cases.append(("edge:black", np.zeros((64, 64, 3), np.uint8), (rng.random((J, 2)) * 60).astype(np.float32)))
    cases.append(("edge:saturated", np.full((64, 64, 3), 255, np.uint8), (rng.random((J, 2)) * 60).astype(np.float32)))
    cases.append(("edge:tiny-image", rng.integers(0, 256, (1, 1, 3), dtype=np.uint8), np.zeros((J, 2), np.float32)))
    if n_broad:
        cases += broad_cases(model, rng, n_broad)
    return cases


def broad_cases(model, rng: np.random.Generator, n: int = 8) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Broad lights (environments: some ambient plus one to three wide von Mises-Fisher lobes ``T E``, every
    other one with a key light; a random albedo per position, 15 %), where
    ``auto``'s broad step can replace the single light; the last two with 5 % and 20 % of the points missing.
    Returns ``n`` (name, image uint8 (H, W, 3), points float32 (J, 2)), NaN rows = missing.

    Each point gets its own 8 x 8 cell, the cells in the order of the values (a snake), so the footprint's taps
    read the point's value or its neighbours' nearly equal ones: the samples are the rendering ``T E``."""
    from scipy.special import spherical_in
    import torch

    from facelight_torch.light.sh import sh_basis

    J, L, cell = model.num_points, model.degree, 8
    band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
    side = int(np.ceil(np.sqrt(J)))
    ij = np.array([(r, cc if r % 2 == 0 else side - 1 - cc) for r in range(side) for cc in range(side)])[:J]
    out = []
    for k in range(n):
        E = 0.2 * rng.random() * np.eye(1, model.T.shape[1])[0]
        if k % 2:  # a key light too (ambient shares 0.2-0.5, where the share's definition matters)
            mu = rng.standard_normal(3)
            mu[2] = abs(mu[2]) + 0.5
            E = E + rng.uniform(1.5, 3.0) * sh_basis(torch.from_numpy(mu / np.linalg.norm(mu)), L).numpy()
        for _ in range(int(rng.integers(1, 4))):
            mu = rng.standard_normal(3)
            mu[2] = abs(mu[2]) + 0.2
            mu /= np.linalg.norm(mu)
            kap = rng.uniform(0.5, 4.0)
            z = 4 * np.pi * np.exp(-kap) * spherical_in(np.arange(L + 1), kap)
            E = E + rng.uniform(0.3, 1.0) * z[band] * sh_basis(torch.from_numpy(mu), L).numpy()
        I = np.clip(model.T @ E, 0, None) * (1.0 + 0.15 * rng.standard_normal(J)).clip(0.5, 1.5)  # skin albedo
        I = I / max(np.median(I), 1e-6) * 0.35
        order = np.argsort(I)
        grid = np.full((side, side), float(I[order[-1]]))
        grid[ij[:, 0], ij[:, 1]] = I[order]
        img = np.kron(grid, np.ones((cell, cell)))
        pts = np.empty((J, 2), np.float32)
        pts[order] = (ij[:, ::-1] * cell + cell / 2).astype(np.float32)  # x, y of each point's cell centre
        if k >= n - 2:
            pts[rng.random(J) < (0.05 if k == n - 2 else 0.2)] = np.nan
        g = np.clip(img * 255, 0, 255)
        out.append((f"broad:{k}", np.stack([g * 0.9, g, g * 1.05], -1).clip(0, 255).astype(np.uint8), pts))
    return out


def check_estimator(onnx_bytes: bytes, model, cases, rtol: float = RTOL) -> dict:
    """Compare the ONNX estimator with the PyTorch module on ``cases``; raises FacelightError on a mismatch.

    Returns the worst relative error per output and, for the ``single`` graph, ``all_valid`` and ``missing``: the
    usable cases that take each branch of its If (every position valid, or some missing); a check set without
    both raises."""
    import onnxruntime as ort
    import torch

    from facelight_torch.light.fast_single import FastSingleEstimator

    from .wrapper import ESTIMATOR_OUTPUTS, broad_auto, export_module

    if broad_auto(model.settings):
        return check_auto(onnx_bytes, model, cases, rtol)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    sess = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])
    est = export_module(model)
    worst = {k: 0.0 for k in ESTIMATOR_OUTPUTS}
    bad = []
    branches = {"all_valid": 0, "missing": 0}  # usable cases per branch of the single graph's If
    for name, img, pts in cases:
        got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": img, "points": pts})))
        with torch.inference_mode():
            ref = {k: v.numpy() for k, v in est(torch.from_numpy(img), torch.from_numpy(pts)).items()}
            if hasattr(est, "sample") and int(ref["status"][0]) == 0:
                v, inside = est.sample(torch.from_numpy(img), torch.from_numpy(pts))
                ok = inside.numpy() & (v.numpy().max(1) < model.settings.saturation)
                branches["all_valid" if ok.all() else "missing"] += 1
        for k in ESTIMATOR_OUTPUTS:
            if k == "status":
                if not np.array_equal(got[k], ref[k]):
                    bad.append(f"{name}: status {got[k].tolist()} vs torch {ref[k].tolist()}")
                continue
            if not np.isfinite(got[k]).all():
                bad.append(f"{name}: {k} not finite")
                continue
            e = _rel(got[k], ref[k])
            worst[k] = max(worst[k], e)
            if e > rtol:
                bad.append(f"{name}: {k} differs by {e:.2e} relative")
    if bad:
        raise FacelightError("ONNX estimator does not match PyTorch: " + "; ".join(bad[:6]))
    if isinstance(est, FastSingleEstimator) and not all(branches.values()):
        raise FacelightError(f"the check set has no usable case for each branch of the graph's If ({branches}): "
                             "the check is incomplete")
    worst.update(branches)
    return worst


def check_auto(onnx_bytes: bytes, model, cases, rtol: float = RTOL) -> dict:
    """The ``auto`` (broad rule) graph against numpy: ``sh``, ``rms``, ``confidence``, the status and the choice
    (``choice`` output vs ``Estimate.model``) against :class:`~facelight_torch.light.estimator.LightEstimator`'s
    auto on the same footprint samples (the PyTorch module's), the single light's direction, intensity and
    ambient (which ``auto`` reports) and, where the broad light won, ``sh_single`` / ``confidence_single`` against the
    PyTorch single-light module. The numpy broad step
    (:meth:`LightEstimator.auto_from_single`) runs on the PyTorch module's single light, the reference of the single
    light as for solver ``single``; numpy's own single light (numba) can differ on near-ties of a mostly ambient
    frame. Returns the worst relative errors, ``switched`` (cases that took the broad light; a check set without
    one raises) and ``numpy_single_differs`` (cases whose choice numpy's own single light would change)."""
    import onnxruntime as ort
    import torch

    from facelight_torch.light.core import STATUS_OK, Y00, Estimate

    from .wrapper import ESTIMATOR_OUTPUTS, export_module

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    sess = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])
    single = export_module(model)  # the single light of auto (torch)
    est = model.estimator  # numpy, solver auto
    worst = {k: 0.0 for k in ESTIMATOR_OUTPUTS if k != "status"}
    bad, switched, choices, single_differs = [], 0, 0, 0
    for name, img, pts in cases:
        got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": img, "points": pts})))
        with torch.inference_mode():
            ref = {k: v.numpy() for k, v in single(torch.from_numpy(img), torch.from_numpy(pts)).items()}
            v, inside = single.sample(torch.from_numpy(img), torch.from_numpy(pts))
        I = v.numpy()[:, ::-1].astype(np.float64)  # BGR -> RGB
        I[~inside.numpy()] = np.nan
        r = est.estimate(I)  # numpy end to end (its own single light, numba)
        if int(ref["status"][0]) == STATUS_OK:
            # the broad step of numpy on the PyTorch module's single light (the single light's reference, as for
            # solver single): a near-tie of the single light's search between numba and torch is not the graph's
            ok = inside.numpy() & (v.numpy().max(1) < est.settings.saturation)
            inten = float(ref["intensity"][0])
            r1 = Estimate(ref["sh"].astype(np.float64), ref["direction"].astype(np.float64), inten,
                          float(ref["ambient"][0]) + Y00 * inten, float(ref["confidence"][0]), True, "", "single",
                          float(ref["rms"][0]), ok.astype(np.float64))
            r_np = r
            r = est.auto_from_single(I, r1)
            if r_np.usable and (r_np.model != r.model):
                single_differs += 1
        st = int(got["status"][0])
        if (st == STATUS_OK) != r.usable or st != int(ref["status"][0]):
            bad.append(f"{name}: status {st} vs numpy usable {r.usable}, torch {int(ref['status'][0])}")
            continue
        ch = int(got["choice"][0])
        if ch != int(r.usable and r.model != "single"):
            bad.append(f"{name}: choice {ch} vs numpy {r.model}")
            continue
        switched += ch
        choices += 1
        if not r.usable:
            continue
        for k, want in (("sh", r.sh), ("rms", [r.rms]), ("confidence", [r.confidence]),
                        ("direction", ref["direction"]), ("intensity", ref["intensity"]),
                        ("ambient", ref["ambient"])):
            e = _rel(got[k], np.asarray(want, np.float64).reshape(np.shape(got[k])))
            worst[k] = max(worst[k], e)
            if e > rtol:
                bad.append(f"{name}: {k} differs by {e:.2e} relative")
        if ch and "sh_single" in got:  # the single light beside the broad one (the video loop's BroadGate)
            for k, want in (("sh_single", ref["sh"]), ("confidence_single", ref["confidence"])):
                e = _rel(got[k], np.asarray(want, np.float64).reshape(np.shape(got[k])))
                worst[k] = max(worst.get(k, 0.0), e)
                if e > rtol:
                    bad.append(f"{name}: {k} differs by {e:.2e} relative")
    if bad:
        raise FacelightError("ONNX auto estimator does not match numpy: " + "; ".join(bad[:6]))
    if not switched:
        raise FacelightError("the auto check set has no case where the broad light wins: the check is incomplete")
    worst["switched"] = switched
    worst["numpy_single_differs"] = single_differs  # choices numpy's own (numba) single light would change
    return worst


def check_shading(onnx_bytes: bytes, degree: int, rng: np.random.Generator, rtol: float = RTOL) -> float:
    """Compare the ONNX shading graph with :func:`sh_shading` on random inputs (V = 1, 7, 5000)."""
    import onnxruntime as ort
    import torch

    from facelight_torch.light.shading import sh_shading

    K = (degree + 1) ** 2
    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    for V in (1, 7, 5000):
        t = rng.standard_normal((V, K)).astype(np.float32)
        e = rng.standard_normal((3, K)).astype(np.float32)
        got = sess.run(None, {"transfer": t, "sh": e})[0]
        ref = sh_shading(torch.from_numpy(t), torch.from_numpy(e)).numpy()
        err = _rel(got, ref, 1.0)
        worst = max(worst, err)
        if err > rtol or got.shape != (V, 3):
            raise FacelightError(f"ONNX shading does not match PyTorch for V={V}: {err:.2e} relative, shape "
                                 f"{got.shape}")
    return worst


def _checked_export(model_path: str | Path, opset: int, yale: bool, seed: int, solver: str | None = None) -> tuple:
    """(model, estimator bytes, shading bytes, check cases, worst estimator errors, worst shading error) of a
    ``.npz`` model (with its estimator's ``solver`` replaced when given) whose graphs passed the
    onnxruntime-vs-PyTorch check (nothing is written)."""
    from facelight_torch.light.model import FaceLightModel

    from .wrapper import broad_auto, export_estimator_bytes, export_shading_bytes

    if Path(model_path).suffix.lower() == ".onnx":
        raise FacelightError(f"{model_path}: already an ONNX model; --model takes the .npz model to export "
                             "(e.g. models/default.npz)")
    model = FaceLightModel.load(model_path)
    if solver is not None and solver != model.settings.solver:
        try:
            model = model.with_settings(solver=solver)
        except ValueError as e:
            raise FacelightError(f"--solver {solver!r}: {e}") from None
    try:
        est_bytes = export_estimator_bytes(model, opset)
        shade_bytes = export_shading_bytes(model.degree, opset)
    except (RuntimeError, ValueError) as e:
        raise FacelightError(f"export failed: {e}") from None
    rng = np.random.default_rng(seed)
    cases = check_cases(model, rng, yale=yale, n_broad=8 if broad_auto(model.settings) else 0)
    worst = check_estimator(est_bytes, model, cases)
    worst_sh = check_shading(shade_bytes, model.degree, rng)
    return model, est_bytes, shade_bytes, cases, worst, worst_sh


def _report(model, out: Path, shading_out: Path, est_bytes: bytes, shade_bytes: bytes, cases, worst: dict,
            worst_sh: float, opset: int) -> None:
    errs = ", ".join(f"{k} {v:.1e}" for k, v in worst.items()
                     if k not in ("status", "switched", "numpy_single_differs", "all_valid", "missing"))
    if "all_valid" in worst:
        errs += (f" (usable inputs with every position valid {worst['all_valid']}, with missing positions "
                 f"{worst['missing']}: both branches of the graph's If)")
    if "switched" in worst:
        errs += (f" (auto vs numpy's broad step; the broad light on {worst['switched']} inputs, the choice "
                 f"identical; numpy's own single light would change {worst['numpy_single_differs']})")
    n_yale = sum(c[0].startswith("yale:") for c in cases)
    print(f"checked estimator on {len(cases)} inputs ({n_yale} Yale B, synthetic, random, edge "
          f"cases) vs PyTorch: max relative error {errs}; status identical")
    print(f"checked shading graph: max relative error {worst_sh:.1e}")
    print(f"wrote {out} ({len(est_bytes) / 1024:.0f} KiB, J={model.num_points}, L={model.degree}, opset {opset}) "
          f"and {shading_out} ({len(shade_bytes)} bytes)")


def export_model(model_path: str | Path | None, out: str | Path, opset: int = 17, shading_out: str | Path | None = None,
                 yale: bool = True, seed: int = 0, quiet: bool = False, solver: str | None = None) -> dict:
    """Export, check, then write both files atomically; returns a summary dict. A view set's manifest
    (``.json``, :mod:`facelight_torch.light.view_set`) goes to :func:`export_view_set`."""
    from facelight_torch.light.model import default_model_path
    from facelight_torch.light.view_set import is_view_set

    out = Path(out)
    if model_path is not None and is_view_set(model_path):
        if shading_out is not None:
            raise FacelightError("--shading-out is for one model; a view set's members get <member>_shading.onnx")
        return export_view_set(model_path, out, opset, yale, seed, quiet, solver)
    if out.suffix != ".onnx":
        raise FacelightError(f"{out}: the output must end in .onnx")
    shading_out = Path(shading_out) if shading_out else out.with_name(out.stem + "_shading.onnx")
    if not 11 <= opset <= 21:
        raise FacelightError(f"--opset must be in 11..21, got {opset}")
    model, est_bytes, shade_bytes, cases, worst, worst_sh = _checked_export(model_path or default_model_path(),
                                                                            opset, yale, seed, solver)
    with atomic_path(out) as t1, atomic_path(shading_out) as t2:
        t1.write_bytes(est_bytes)
        t2.write_bytes(shade_bytes)
    summary = {"out": str(out), "shading_out": str(shading_out), "bytes": len(est_bytes),
               "shading_bytes": len(shade_bytes), "cases": len(cases),
               "yale_cases": sum(c[0].startswith("yale:") for c in cases), "max_rel_error": worst,
               "shading_max_rel_error": worst_sh, "opset": opset}
    if not quiet:
        _report(model, out, shading_out, est_bytes, shade_bytes, cases, worst, worst_sh, opset)
    return summary


def export_view_set(manifest: str | Path, out: str | Path, opset: int = 17, yale: bool = True, seed: int = 0,
                    quiet: bool = False, solver: str | None = None) -> dict:
    """A view set's members exported and checked one by one (:func:`export_model`'s check), then the set
    itself in onnxruntime against the ``.npz`` set on the demo recording's frame 0 (as is, darker, brighter) at
    three head poses (near alone, blended, far alone); only when all pass are the members' ``<stem>.onnx`` /
    ``<stem>_shading.onnx`` (beside ``out``) and the manifest ``out`` (``.json``, the same range, ``.onnx``
    members) written, each atomically."""
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.light.view_set import ViewSetModel, is_view_set

    from .runtime import OnnxLightModel, _demo_input

    out = Path(out)
    if not is_view_set(out):
        raise FacelightError(f"{out}: a view set's output is a manifest ending in .json (e.g. "
                             "models/default_views.onnx.json)")
    if not 11 <= opset <= 21:
        raise FacelightError(f"--opset must be in 11..21, got {opset}")
    vs = ViewSetModel.load(manifest)
    if solver is not None:  # the .npz set the ONNX one is checked against: the same solver
        vs = ViewSetModel(vs.near.with_settings(solver=solver), vs.far.with_settings(solver=solver), vs.views,
                          vs.meta, vs.path, vs.files)
    members = {role: (src, _checked_export(src, opset, yale, seed, solver))
               for role, src in zip(("near", "far"), vs.files)}
    # the whole set in onnxruntime (the members from a temporary folder: nothing is written yet) against the .npz
    yaws = (0.0, 0.5 * (vs.views.full_deg + vs.views.zero_deg), vs.views.zero_deg + 1.0)
    worst_set = 0.0
    frame, lm, _ = _demo_input()
    inputs = [frame, np.clip(frame * 0.6, 0, 255).astype(np.uint8), np.clip(frame * 1.4, 0, 255).astype(np.uint8)]
    with tempfile.TemporaryDirectory(prefix="facelight-export-") as tmp:
        onnx = {}
        for r, m in members.items():
            f = Path(tmp) / f"{r}.onnx"
            f.write_bytes(m[1][1])
            onnx[r] = OnnxLightModel.load(f)
        vs_onnx = ViewSetModel(onnx["near"], onnx["far"], vs.views, {**vs.meta, "exported_from": str(manifest)})
        for img in inputs:
            for yaw in yaws:
                R = rotation_from_euler(yaw, 0.0)
                a, b = vs_onnx.estimate_image(img, lm, rotation=R), vs.estimate_image(img, lm, rotation=R)
                if a.usable != b.usable:
                    raise FacelightError(f"view set check failed: usable {a.usable} (onnxruntime) vs {b.usable} "
                                         f"(numpy) at yaw {yaw:.1f}")
                if a.usable:
                    worst_set = max(worst_set, _rel(a.sh, b.sh))
    if worst_set > 10 * RTOL:
        raise FacelightError(f"view set check failed: onnxruntime vs numpy light differs by {worst_set:.1e} relative")
    written = {}
    for role, (src, (model, est_bytes, shade_bytes, cases, worst, worst_sh)) in members.items():
        o = out.parent / (src.stem + ".onnx")
        so = out.parent / (src.stem + "_shading.onnx")
        with atomic_path(o) as t1, atomic_path(so) as t2:
            t1.write_bytes(est_bytes)
            t2.write_bytes(shade_bytes)
        written[role] = o
        if not quiet:
            _report(model, o, so, est_bytes, shade_bytes, cases, worst, worst_sh, opset)
    vs_onnx.save(out, written["near"], written["far"])
    if not quiet:
        print(f"checked the view set in onnxruntime vs numpy at yaw {', '.join(f'{y:.1f}' for y in yaws)} deg: "
              f"max relative error {worst_set:.1e}; wrote {out}")
    return {"out": str(out), "near": str(written["near"]), "far": str(written["far"]), "set_max_rel_error": worst_set}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="the .npz model (default: the bundled models/default.npz), or a "
                   "view set's .json manifest (its members exported beside --out)")
    p.add_argument("--out", required=True, help="output .onnx estimator (a view set: the output manifest, .json)")
    p.add_argument("--shading-out", default=None, help="output shading graph (default: <out>_shading.onnx)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--solver", default=None, help="export with this estimator solver instead of the model's own "
                   "(e.g. auto: the video loop's; the bundled .onnx files are the .npz models with --solver auto)")
    p.add_argument("--no-yale", action="store_true", help="do not use Yale B images in the check")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def main(args: argparse.Namespace) -> int:
    export_model(args.model, args.out, args.opset, args.shading_out, yale=not args.no_yale, quiet=args.quiet,
                 solver=args.solver)
    return 0
