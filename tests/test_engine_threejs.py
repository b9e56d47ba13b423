"""The light in a real engine: three.js (pinned r170, and r187) in headless Chromium renders a white sphere lit
only by the probe that ``facelight convert`` wrote, and the float pixels must equal facelight's own SH shading
(``albedo * irradiance``, CONVENTIONS.md) of the normals three.js shaded with.

Independent reference: three.js's own shader code (``SphericalHarmonics3`` layout, ``shGetIrradianceAt``,
``BRDF_Lambert``) in a real browser, against facelight's ``sh_basis`` x ``clamped_cosine_bands`` shading.
The same page feeds the WebXR layout through three's ``XREstimatedLight`` and the ARKit planes through the
de-interleaving stated in ``convert.py``. Needs Debian's chromium, Node.js and ``web/node_modules`` (installed by
``scripts/install``); skips with the reason where they are absent, and fails instead when ``CI`` is set.
"""
from __future__ import annotations

import base64
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from facelight_torch.apps.convert import convert_file, convert_light
from facelight_torch.light.sh import band_of_index, clamped_cosine_bands, project_directional, sh_basis
from facelight_torch.light.shading import sh_shading
from facelight_torch.render import web

PAGE_DIR = Path(__file__).with_name("engine")
SIZE = 64
TOL = 1e-3  # per-pixel relative error on the exact material
FLOOR = 1e-2  # relative error is taken against max(|reference|, FLOOR * the case's brightest pixel)


def _unit(v) -> torch.Tensor:
    t = torch.tensor(v, dtype=torch.float64)
    return t / t.norm()


def _delta(d, rgb=(1.0, 1.0, 1.0), ambient=0.0) -> np.ndarray:
    e = project_directional(_unit(d), 2).numpy().copy()
    e[0] += ambient
    return np.asarray(rgb, np.float64)[:, None] * e[None]


def _cases() -> dict[str, np.ndarray]:
    """Known lights (3, 9) radiance: 6 axis directions, a coloured light, ambient, an asymmetric direction."""
    c = {f"{s}{a}": _delta([float(sign) * (i == k) for k in range(3)])
         for i, a in enumerate("xyz") for s, sign in (("+", 1), ("-", -1))}
    c["coloured"] = _delta((-0.4, 0.6, 0.7), rgb=(1.0, 0.55, 0.2), ambient=0.15)
    amb = np.zeros((3, 9))
    amb[:, 0] = [0.3, 0.45, 0.6]
    c["ambient"] = amb
    # every one of the 9 coefficients distinct: a swapped band, sign or axis shows
    c["asymmetric"] = _delta((0.31, 0.52, 0.79), rgb=(0.9, 1.0, 0.8), ambient=0.05)
    return c


def _direction(sh: np.ndarray) -> np.ndarray:
    v = np.array([0.2126, 0.7152, 0.0722]) @ sh
    d = np.array([v[3], v[1], v[2]])
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.array([0.0, 0.0, 1.0])


def _reference(normals: np.ndarray, sh: np.ndarray) -> np.ndarray:
    """facelight's shading of a white unoccluded surface: transfer A_l Y_lm(n) (CONVENTIONS.md) . light."""
    n = torch.from_numpy(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    transfer = sh_basis(n, 2) * clamped_cosine_bands(2)[band_of_index(2)]
    return sh_shading(transfer, torch.from_numpy(sh)).numpy()


def _decode(b64: str) -> np.ndarray:
    """base64 Float32 RGBA, bottom row first (glReadPixels) -> (SIZE, SIZE, 4), top row first."""
    return np.frombuffer(base64.b64decode(b64), np.float32).reshape(SIZE, SIZE, 4)[::-1].astype(np.float64)


def _rel_error(engine: np.ndarray, ref: np.ndarray) -> np.ndarray:
    floor = FLOOR * max(float(np.abs(ref).max()), 1e-12)
    return np.abs(engine - ref) / np.maximum(np.abs(ref), floor)


def write_lighting(path: Path, lights: dict[str, np.ndarray]) -> None:
    """A ``lighting.jsonl`` with one frame per light (as ``facelight run`` writes it)."""
    rows = []
    for i, sh in enumerate(lights.values()):
        lum = np.array([0.2126, 0.7152, 0.0722]) @ sh
        rows.append({"frame": i, "t": i / 30, "face": True, "usable": True, "sh": sh.tolist(),
                     "direction": _direction(sh).tolist(),
                     "intensity": float(np.linalg.norm(lum[1:4]) / math.sqrt(3 / (4 * math.pi))),
                     "confidence": 1.0})
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def make_site(tmp: Path, name: str, version: str, cases: list[dict], materials: list[str]) -> None:
    """A folder ``tmp/name`` with tests/engine/probe.*, the pinned three.js ``version`` and the cases."""
    site = tmp / name
    site.mkdir()
    for f in ("probe.html", "probe.js"):
        shutil.copyfile(PAGE_DIR / f, site / f)
    web.copy_three(site, version)
    (site / "cases.json").write_text(json.dumps({"size": SIZE, "materials": materials, "cases": cases}))


def render_in_browser(tmp: Path, sites: list[str]) -> dict[str, dict]:
    """Open every site's probe.html in one chromium; returns site name -> the page result."""
    with web.serve_folder(tmp) as url:
        pages = web.run_pages([{"url": f"{url}{n}/probe.html", "screenshot": None} for n in sites],
                              viewport=(SIZE, SIZE))
    out = {}
    for n, page in zip(sites, pages):
        assert page["error"] is None, f"{n}: {page['error']}; console: {page['console']}"
        res = page["result"]
        assert res is not None and "error" not in res, f"{n}: page failed: {res}; console: {page['console']}"
        out[n] = res
    return out


@pytest.fixture(scope="module")
def lights() -> dict[str, np.ndarray]:
    return _cases()


@pytest.fixture(scope="module")
def converted(tmp_path_factory, lights) -> dict[str, list[dict]]:
    """The known lights through ``facelight convert`` (the file path), per engine: one frame per light."""
    tmp = tmp_path_factory.mktemp("convert")
    src = tmp / "lighting.jsonl"
    write_lighting(src, lights)
    return {e: json.loads(convert_file(src, e, tmp / f"{e}.json").read_text())["frames"]
            for e in ("threejs", "webxr", "arkit")}


def _page_cases(lights, converted, paths=("threejs", "webxr", "arkit")) -> list[dict]:
    return [{"name": name, **{e: converted[e][i] for e in paths}} for i, name in enumerate(lights)]


R187_CASES = ["+z", "coloured", "ambient", "asymmetric"]


def _broken_cases(lights) -> list[dict]:
    """Negative controls: a dropped pi, a flipped x axis, a swapped band-2 pair (xy <-> yz)."""
    sh = lights["asymmetric"]
    good = convert_light(sh, _direction(sh), 1.0, "threejs")
    no_pi = convert_light(sh, _direction(sh), 1.0, "threejs", scale=1.0)
    flip = dict(good, coefficients=[[-v for v in c] if k in (3, 7, 4) else c
                                    for k, c in enumerate(good["coefficients"])])  # x -> -x
    swap = dict(good, coefficients=[good["coefficients"][{4: 5, 5: 4}.get(k, k)] for k in range(9)])
    return [{"name": n, "threejs": f} for n, f in (("no_pi", no_pi), ("flip_x", flip), ("swap_xy_yz", swap))]


@pytest.fixture(scope="module")
def pages(web_engine, tmp_path_factory, lights, converted) -> dict[str, dict]:
    """One chromium run: r170 (all lights, all paths), r170 negative controls, r187 (materials)."""
    tmp = tmp_path_factory.mktemp("web")
    make_site(tmp, "r170", "r170", _page_cases(lights, converted), ["standard", "lambert", "physical_spec0"])
    make_site(tmp, "broken", "r170", _broken_cases(lights), ["standard"])
    make_site(tmp, "r187", "r187", [c for c in _page_cases(lights, converted, ("threejs",))
                                    if c["name"] in R187_CASES], ["standard", "lambert", "physical_spec0"])
    return render_in_browser(tmp, ["r170", "broken", "r187"])


@pytest.fixture(scope="module")
def r170(pages) -> dict:
    return pages["r170"]


def _by(res: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    nrm = _decode(res["normals"])
    mask = nrm[..., 3] > 0.5
    normals = 2.0 * nrm[..., :3][mask] - 1.0
    renders = {(r["case"], r["path"], r["material"]): _decode(r["pixels"])[..., :3][mask] for r in res["renders"]}
    return mask, normals, renders


def test_r170_probe_matches_facelight_shading(r170, lights) -> None:
    """Every light, every path (threejs layout, WebXR via XREstimatedLight, ARKit planes), exact materials."""
    assert r170["revision"] == "170"
    mask, normals, renders = _by(r170)
    assert mask.sum() > 0.7 * math.pi / 4 * SIZE * SIZE  # the sphere fills the frame
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
    worst = {}
    for (case, path, material), px in renders.items():
        ref = _reference(normals, lights[case])
        err = float(_rel_error(px, ref).max())
        worst[f"{case}/{path}/{material}"] = err
    bad = {k: v for k, v in worst.items() if v > TOL}
    assert not bad, f"per-pixel relative error above {TOL}: {bad}"
    assert len(worst) == len(lights) * 5  # 3 materials on the threejs layout + webxr + arkit


def test_r170_light_is_where_the_light_is(r170, lights) -> None:
    """Not only equal numbers: the brightest pixel's normal is the light direction (no shared sign error)."""
    _, normals, renders = _by(r170)
    for case in ("+x", "-y", "asymmetric", "coloured"):
        px = renders[(case, "threejs", "standard")].sum(axis=1)
        d = _direction(lights[case])
        if d[2] > 0:  # the lit side faces the camera
            assert float(normals[int(np.argmax(px))] @ d) > 0.99, case


def test_xr_estimated_light_primary_light(r170, lights, converted) -> None:
    """three's XREstimatedLight puts its DirectionalLight at primaryLightDirection (toward the light), colour x
    intensity = primaryLightIntensity, probe intensity 1."""
    for xr, (i, name) in zip(r170["xr"], enumerate(lights)):
        assert xr["case"] == name
        w = converted["webxr"][i]
        assert xr["probeIntensity"] == 1.0
        d = np.array([w["primaryLightDirection"][k] for k in "xyz"])
        np.testing.assert_allclose(xr["direction"], d, atol=1e-6)
        if name != "ambient":
            np.testing.assert_allclose(d, _direction(lights[name]), atol=1e-6)
        rgb = np.array([w["primaryLightIntensity"][k] for k in "xyz"])
        np.testing.assert_allclose(np.asarray(xr["color"]) * xr["intensity"], rgb, rtol=1e-5, atol=1e-6)


def test_the_test_sees_a_broken_layout(pages, lights) -> None:
    """Negative controls through the same browser: a dropped pi gives exactly 1/pi; a flipped x axis and a swapped
    band-2 pair fail the tolerance by orders of magnitude."""
    sh = lights["asymmetric"]
    res = pages["broken"]
    _, normals, renders = _by(res)
    ref = _reference(normals, sh)
    lit = ref.sum(axis=1) > 0.1 * ref.sum(axis=1).max()
    ratio = renders[("no_pi", "threejs", "standard")][lit] / ref[lit]
    np.testing.assert_allclose(ratio, 1 / math.pi, rtol=1e-4)
    for n in ("flip_x", "swap_xy_yz"):
        assert float(_rel_error(renders[(n, "threejs", "standard")], ref).max()) > 100 * TOL, n


def test_r187_materials(pages, lights) -> None:
    """three r187: MeshLambertMaterial and MeshPhysicalMaterial(specularIntensity 0) still match exactly;
    MeshStandardMaterial is darker by a factor that depends only on the viewing angle (its default 4 %
    specular layer's energy is taken out of the probe's diffuse), 1.5-7 % here (documented in convert.py)."""
    names = R187_CASES
    res = pages["r187"]
    assert res["revision"] == "187"
    _, normals, renders = _by(res)
    ratios = []
    for case in names:
        ref = _reference(normals, lights[case])
        for m in ("lambert", "physical_spec0"):
            assert float(_rel_error(renders[(case, "threejs", m)], ref).max()) <= TOL, (case, m)
        lit = ref.min(axis=1) > 0.05 * ref.max()
        r = renders[(case, "threejs", "standard")][lit] / ref[lit]
        ratios.append((normals[lit][:, 2], r.mean(axis=1)))
    # the same factor for every light at the same viewing angle: a function of n.v (= n_z) alone
    nz = np.concatenate([a for a, _ in ratios])
    rr = np.concatenate([b for _, b in ratios])
    order = np.argsort(nz)
    fit = np.polyval(np.polyfit(nz[order], rr[order], 6), nz)
    assert float(np.abs(rr - fit).max()) < 2e-3
    dark = 1 - rr
    assert 0.01 < dark.min() and dark.max() < 0.08, (dark.min(), dark.max())


def test_arkit_layout_against_the_three_layout(lights, converted) -> None:
    """No browser: the ARKit/SceneKit planes (r0..r8, g0..g8, b0..b8) are the three.js triplets de-interleaved
    (the page renders them, test_r170_probe_matches_facelight_shading); primaryLightDirection is the direction the
    light travels (minus the WebXR/three.js one); lumens = luminance-weighted WebXR intensity x 1000."""
    lum = np.array([0.2126, 0.7152, 0.0722])
    for i, name in enumerate(lights):
        a, t, w = converted["arkit"][i], converted["threejs"][i], converted["webxr"][i]
        planes = np.asarray(a["sphericalHarmonicsCoefficients"]).reshape(3, 9)
        np.testing.assert_array_equal(planes.T, np.asarray(t["coefficients"]))
        np.testing.assert_array_equal(np.asarray(w["sphericalHarmonicsCoefficients"]).reshape(9, 3),
                                      np.asarray(t["coefficients"]))
        np.testing.assert_allclose(a["primaryLightDirection"], -np.asarray(t["primaryLightDirection"]), atol=0)
        rgb = np.array([w["primaryLightIntensity"][k] for k in "xyz"])
        assert a["primaryLightIntensity"] == pytest.approx(float(lum @ rgb) * 1000.0, rel=1e-9)
