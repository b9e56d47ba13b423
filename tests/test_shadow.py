"""The object's shadow on the face (render/shadow.py) against an independent reference: for pixels of the rendered
mean face, a ray from the camera finds the head proxy's surface, and the irradiance of the SH light there is
integrated by brute force (uniform directions, trimesh ray casting against the full-resolution proxy with and
without the cap; not prt.py's lattice, control variate or Embree wrapper, not the decimated receiver)."""
from __future__ import annotations

import numpy as np

from facelight_torch.face.head_frame import HEAD_FROM_SFM
import pytest
import torch

from facelight_torch.light.sh import project_directional

W = H = 320
T_HEAD = np.array([0.0, 10.0, -420.0])
# the head pose whose SFM-frame pose is the identity: the proxy, the cap and the probes below are in the SFM frame
# at identity, and the camera-frame lights of the tests are handed to the compositor in the head frame (_both)
R_HEAD = HEAD_FROM_SFM.T


@pytest.fixture(scope="module")
def comp(sfm_dir, cache_env):
    from facelight_torch.render.compositor import Compositor

    c = Compositor(W, H, gamma=None)
    yield c
    c.close()


@pytest.fixture(scope="module")
def frame(sfm_dir):
    from facelight_torch.face.tracking import Camera, render_mean_face

    return render_mean_face(Camera.for_frame(W, H), R_HEAD, T_HEAD, light_dir=(0.0, 0.2, 1.0))


def _light(d, strength: float = 1.0, ambient: float = 0.3) -> np.ndarray:
    v = torch.tensor(d, dtype=torch.float64)
    sh = project_directional(v / v.norm(), 2).expand(3, -1).numpy().copy() * strength
    sh[:, 0] += ambient
    return sh


def _both(comp, frame, sh, asset):
    from facelight_torch.render.compositor import light_to_head

    sh = light_to_head(sh, R_HEAD)  # the compositor takes the head-frame light
    comp.shadow = True
    on = comp.render(frame, R_HEAD, T_HEAD, sh, asset)
    comp.shadow = False
    off = comp.render(frame, R_HEAD, T_HEAD, sh, asset)
    comp.shadow = True
    return on, off


@pytest.fixture(scope="module")
def probes(sfm_dir, frame):
    """Forehead and upper-face pixels (row, col), their surface points and normals on the full head proxy (SFM
    frame), well inside the face mask and facing the camera."""
    import trimesh
    from scipy.spatial import cKDTree

    from facelight_torch.camera import PIXEL_CENTRE
    from facelight_torch.render.assets import face_anchors, head_proxy

    hp = head_proxy()
    mesh = trimesh.Trimesh(hp.vertices, hp.faces, process=False)
    rows, cols = np.mgrid[40:200:6, 100:221:6]
    rows, cols = rows.ravel(), cols.ravel()
    # the ray through the centre of pixel (row, col): at (col + PIXEL_CENTRE, row + PIXEL_CENTRE) from the image's
    # corner (CONVENTIONS.md), principal point (W/2, H/2), focal W
    x, y = cols + PIXEL_CENTRE, rows + PIXEL_CENTRE
    d = np.stack([(x - W / 2.0) / W, -(y - H / 2.0) / W, -np.ones(len(rows))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    org = np.repeat((-T_HEAD)[None], len(d), axis=0)  # the camera centre in the SFM frame (SFM pose = identity)
    loc, ray, tri = mesh.ray.intersects_location(org, d, multiple_hits=False)
    n = mesh.face_normals[tri]
    on_face = np.all(hp.faces[tri] < hp.num_face_vertices, axis=1)
    f = hp.faces[(hp.faces < hp.num_face_vertices).all(axis=1)]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    border = hp.vertices[np.unique(u[c == 1])]
    inner = cKDTree(border).query(loc)[0] > 20.0
    facing = (n * -d[ray]).sum(1) > 0.5
    above = loc[:, 1] > face_anchors().nose_tip[1]  # the upper face: where a cap's brim can shade
    ok = on_face & inner & facing & above
    return rows[ray[ok]], cols[ray[ok]], loc[ok], n[ok]


def _reference_ratio(points, normals, sh, asset, n_dirs: int = 6000) -> np.ndarray:
    """irradiance(with the object) / irradiance(without), grey light: brute-force integral over uniform
    directions of V(w) max(n . w, 0) E(w), V from trimesh ray casts (full-resolution head proxy)."""
    import trimesh

    from facelight_torch.light.sh import fibonacci_sphere, sh_basis
    from facelight_torch.render.assets import head_proxy
    from facelight_torch.render.shadow import shadow_light

    sh = shadow_light(sh)  # the light the shadow is defined with (deringed); the integral below is independent
    hp = head_proxy()
    head = trimesh.Trimesh(hp.vertices, hp.faces, process=False)
    both = trimesh.util.concatenate([head, trimesh.Trimesh(asset.vertices, asset.faces, process=False)])
    w = fibonacci_sphere(n_dirs, torch.float64).numpy()
    Ew = sh_basis(torch.from_numpy(w), 2).numpy() @ sh[0]  # radiance of the light per direction (grey)
    out = []
    for p, n in zip(points, normals):
        cos = w @ n
        up = cos > 0
        dirs = w[up]
        org = np.repeat((p + 0.05 * n)[None], len(dirs), axis=0)
        free_head = ~head.ray.intersects_any(org, dirs)
        free_both = ~both.ray.intersects_any(org, dirs)
        g = cos[up] * Ew[up]
        out.append(float((g * free_both).sum() / (g * free_head).sum()))
    return np.array(out)


def test_cap_shadow_on_forehead_under_top_light(comp, frame, probes) -> None:
    """A top light: the pixels under the brim get darker by the expected ratio; nothing is brightened; pixels
    outside the face are unchanged."""
    from facelight_torch.render.assets import get_asset

    cap = get_asset("cap")
    sh = _light((0.0, 1.0, 0.35))
    on, off = _both(comp, frame, sh, cap)
    drawn = np.any(off != frame, axis=2)  # the cap itself
    import cv2

    near_cap = cv2.dilate(drawn.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    # never brightening; outside the face (background, hair) unchanged
    assert np.all(on[~near_cap].astype(int) <= off[~near_cap].astype(int))
    bg = np.all(frame == frame[0, 0], axis=2) & ~near_cap
    assert bg.sum() > 30000 and np.array_equal(on[bg], off[bg])
    r, c, p, n = probes
    keep = ~near_cap[r, c] & (off[r, c].min(axis=1) > 40)
    r, c, p, n = r[keep], c[keep], p[keep], n[keep]
    expect = _reference_ratio(p, n, sh, cap)
    shaded = expect < 0.85
    assert shaded.sum() >= 10, shaded.sum()  # the brim does shade the upper face
    got = on[r, c].astype(float).mean(axis=1) / off[r, c].astype(float).mean(axis=1)
    err = got[shaded] - expect[shaded]
    # tolerance: PRT noise (256 rays: ~0.03), the decimated receiver (~1 mm) and per-vertex interpolation of
    # the ratio over ~6 mm triangles on the shadow's gradient, 8-bit rounding of the layer and the pixels
    assert np.median(np.abs(err)) < 0.06 and np.abs(err).max() < 0.2, (np.median(np.abs(err)), np.abs(err).max())
    lit = expect > 0.98
    if lit.any():  # what the brim does not shade stays as it was
        assert np.all(got[lit] > 0.93)


def test_light_from_below_little_forehead_shadow(comp, frame, probes) -> None:
    """A light from below: the brim does not block it, so the forehead keeps far more of its light than under a
    top light. Not all of it: a degree-2 light is a broad lobe that still reaches the upper-front directions the
    brim covers (the independent reference: median ratio 0.99 over the probes, 0.71-0.82 right under the brim; the
    layer agrees with it)."""
    from facelight_torch.face.tracking import Camera, render_mean_face
    from facelight_torch.render.assets import get_asset

    cap = get_asset("cap")
    r, c, p, n = probes
    below = _light((0.0, -1.0, 0.35), ambient=0.05)
    top = _light((0.0, 1.0, 0.35), ambient=0.05)
    fb = render_mean_face(Camera.for_frame(W, H), R_HEAD, T_HEAD, light_dir=(0.0, -1.0, 0.35))
    on_b, off_b = _both(comp, fb, below, cap)
    on_t, off_t = _both(comp, frame, top, cap)
    k = ~np.any(off_b != fb, axis=2)[r, c] & (off_b[r, c].min(axis=1) > 40)
    r, c, p, n = r[k], c[k], p[k], n[k]
    got_b = on_b[r, c].astype(float).mean(1) / off_b[r, c].astype(float).mean(1)
    got_t = on_t[r, c].astype(float).mean(1) / off_t[r, c].astype(float).mean(1)
    assert k.sum() > 20
    assert np.median(1 - got_b) < 0.5 * np.median(1 - got_t), (np.median(got_b), np.median(got_t))
    expect = _reference_ratio(p, n, below, cap)
    err = got_b - expect
    assert np.median(np.abs(err)) < 0.06 and np.abs(err).max() < 0.25, (np.median(np.abs(err)), np.abs(err).max())


def test_shadow_follows_the_light(comp, frame, probes) -> None:
    """Light from the image's right (the face's left, +x): the shadow falls on the other side of the face
    than with the light from the left; ambient only: only the soft occlusion under the brim (weaker than the
    top light's shadow, but there)."""
    from facelight_torch.render.assets import get_asset

    cap = get_asset("cap")
    r, c, _, _ = probes

    def darkening(sh):
        on, off = _both(comp, frame, sh, cap)
        k = ~np.any(off != frame, axis=2)[r, c]
        return (off[r, c].astype(float).mean(1) - on[r, c].astype(float).mean(1)) * k

    right = darkening(_light((1.0, 0.6, 0.3), ambient=0.05))
    left = darkening(_light((-1.0, 0.6, 0.3), ambient=0.05))
    mid = W / 2.0
    # light from +x (image right) lifts the brim's shadow toward the image's left side of the face
    assert right[c < mid - 10].mean() > right[c > mid + 10].mean() + 1.0
    assert left[c > mid + 10].mean() > left[c < mid - 10].mean() + 1.0
    top = darkening(_light((0.0, 1.0, 0.35)))
    amb = darkening(_light((0.0, 1.0, 0.0), strength=0.0, ambient=1.0))
    assert 0.5 < amb.max() and amb.mean() < top.mean()


def test_no_shadow_flag_and_other_objects(comp, frame) -> None:
    """``shadow=False`` leaves the face as it was (only the object is drawn); the nose ball's shadow is small
    and the glasses shade the eyes under a frontal light."""
    from facelight_torch.render.assets import get_asset

    sh = _light((0.0, 0.3, 1.0))
    for name in ("nose", "glasses"):
        on, off = _both(comp, frame, sh, get_asset(name))
        drawn = np.any(off != frame, axis=2)
        assert np.array_equal(off[~drawn], frame[~drawn])  # --no-shadow: nothing but the object changes
        darker = (off.astype(int) - on.astype(int)).max(axis=2) > 3
        assert darker.sum() > 20, (name, darker.sum())
        assert np.all(on.astype(int) <= off.astype(int) + 1)


def test_shadow_transfer_shapes_and_errors(sfm_dir, cache_env) -> None:
    from facelight_torch.errors import InputError
    from facelight_torch.render.assets import get_asset
    from facelight_torch.render.shadow import shadow_transfer

    st = shadow_transfer(get_asset("cap"))
    V = len(st.vertices)
    assert st.with_object.shape == st.without_object.shape == (V, 9) and st.weight.shape == (V,)
    assert 0 < len(st.faces) <= 2000 and st.weight.min() == 0.0 and st.weight.max() == 1.0
    # the object only takes light away from the unshadowed DC term (a uniform light sees more sky without it)
    assert np.all(st.with_object[:, 0] <= st.without_object[:, 0] + 1e-6)
    v, f = np.zeros((3, 3), np.float32), np.array([[0, 1, 2]])
    with pytest.raises(InputError, match="face vertices"):
        shadow_transfer(get_asset("cap"), receiver=(v, f, 7))


def test_shadow_light_window_removes_the_antipodal_lobe() -> None:
    """The Hann-windowed delta light has zero radiance opposite the light (the unwindowed one 3 / (4 pi))."""
    from facelight_torch.light.sh import sh_basis
    from facelight_torch.render.shadow import shadow_light

    d = torch.tensor([0.3, -0.8, 0.52], dtype=torch.float64)
    d = d / d.norm()
    e = project_directional(d, 2).numpy()[None].repeat(3, axis=0)
    y = sh_basis(-d[None], 2).numpy()[0]
    assert abs(float(e[0] @ y) - 3 / (4 * np.pi)) < 1e-9
    assert abs(float(shadow_light(e)[0] @ y)) < 1e-12


def test_coarse_receiver_shadow_matches_the_full_head(sfm_dir, cache_env) -> None:
    """The bundled coarse proxy (for machines without the SFM) as shadow receiver: its per-vertex ratio under the
    cap agrees with the brute-force ratio at the same places on the full-resolution head (nearest SFM vertex,
    its normal; trimesh ray casts, :func:`_reference_ratio`). The former Delaunay-over-x, y triangulation folded
    beside the eye: a vertex whose normal pointed into the head got ratio 0.32 against 0.76 (a dark streak on the
    cheek at large yaw)."""
    from scipy.spatial import cKDTree

    from facelight_torch.face.tracking import load_template
    from facelight_torch.render.assets import get_asset, head_proxy
    from facelight_torch.render.compositor import baked_occluder
    from facelight_torch.render.prt import vertex_normals
    from facelight_torch.render.shadow import RATIO_EPS, peak_irradiance, shadow_light, shadow_transfer

    cap = get_asset("cap")
    v, f = baked_occluder()
    st = shadow_transfer(cap, receiver=(v, f, len(load_template())))
    sh = _light((0.0, 1.0, 0.35))
    e = shadow_light(sh)
    eps = RATIO_EPS * np.maximum(peak_irradiance(e), 1e-9)
    ratio = np.clip((st.with_object @ e.T + eps) / (st.without_object @ e.T + eps), 0, 1)[:, 0]
    idx = np.flatnonzero(st.weight >= 1.0)  # inside the mask (the layer fades out towards its rim)
    hp = head_proxy()
    nf = hp.num_face_vertices
    sv = hp.vertices[:nf].astype(np.float64)
    sn = vertex_normals(sv, hp.faces[(hp.faces < nf).all(axis=1)])
    _, j = cKDTree(sv).query(st.vertices[idx].astype(np.float64))
    expect = _reference_ratio(sv[j], sn[j], sh, cap, n_dirs=3000)
    err = np.abs(ratio[idx] - expect)
    assert len(idx) > 300 and (expect < 0.85).sum() > 20
    # measured: median 0.012, max 0.125 (the coarse mesh against the full one under the brim); before: max 0.435
    assert np.median(err) < 0.04 and err.max() < 0.2, (np.median(err), err.max(), idx[np.argmax(err)])


@pytest.mark.parametrize("name", ["cap", "nose"])
def test_composite_is_the_layers_over_the_frame(comp, frame, name) -> None:
    """``render`` = the frame darkened by the shadow layer, then the object's premultiplied layer over it, here
    in integer arithmetic (``round(x k / 255) = (x k + 127) // 255``: 255 is odd, so there are no ties), and the
    shadow layer the GL read-back with its channels reversed by numpy (the previous read-back path)."""
    import cv2

    from facelight_torch.render.assets import get_asset
    from facelight_torch.render.compositor import light_to_head, to_bgr

    asset = get_asset(name)
    sh = light_to_head(_light((0.3, 0.8, 0.5)), R_HEAD)
    comp.shadow = True
    out = comp.render(frame, R_HEAD, T_HEAD, sh, asset)  # also leaves the frame's SFM-frame pose and light
    layer = comp._shadow_for(comp._assets[name])
    comp._renderer.make_current()
    layer.submit(comp._r_sfm, T_HEAD, comp._e_sfm, comp.gamma)
    rw, rh, w, h = layer._pending[0][:4]
    rgba = layer._fbs[0].read(rw, rh, resolved=True)  # top row first (a view), RGBA
    a_ref = cv2.resize(np.ascontiguousarray(rgba[:, :, 2::-1]), (w, h), interpolation=cv2.INTER_LINEAR)
    a, (rs, cs) = layer.collect()
    assert a.shape == (h, w, 3) and np.array_equal(a, a_ref)
    assert (a > 0).sum() > 100  # the shadow darkens something
    obj, _ = comp.render_layer(R_HEAD, T_HEAD, sh, asset)  # (H, W, 4) premultiplied RGB + alpha
    alpha = obj[:, :, 3:4].astype(np.int64)
    assert (alpha > 0).sum() > 100
    expect = to_bgr(frame).astype(np.int64)
    expect[rs, cs] = (expect[rs, cs] * (255 - a) + 127) // 255
    expect = np.minimum((expect * (255 - alpha) + 127) // 255 + obj[:, :, 2::-1], 255)
    assert np.array_equal(out, expect.astype(np.uint8))


def _cache_fetches(faces: np.ndarray, size: int = 256, segment: int = 4096) -> int:
    """Vertices fetched (shaded) by a direct-mapped cache of ``size`` recent indices, reset every ``segment``
    indices: the model of llvmpipe's vertex fetch that ``vertex_cache_order`` is for."""
    idx, n = np.asarray(faces).reshape(-1), 0
    for s in range(0, len(idx), segment):
        cache: dict = {}
        for i in idx[s:s + segment].tolist():
            if cache.get(i % size) != i:
                cache[i % size], n = i, n + 1
    return n


def test_receiver_draw_order_same_picture_fewer_fetches(comp, frame, monkeypatch) -> None:
    """The receiver drawn in ``vertex_cache_order`` gives the same layer as the mesh in its stored order (the
    previous path), same triangles, and each vertex is fetched about once (it was about twice)."""
    from facelight_torch.render import prt_gl, shadow
    from facelight_torch.render.assets import get_asset
    from facelight_torch.render.compositor import light_to_head

    cap = get_asset("cap")
    comp.shadow = True
    comp.render(frame, R_HEAD, T_HEAD, light_to_head(_light((0.2, 0.9, 0.4)), R_HEAD), cap)
    new = comp._shadow_for(comp._assets["cap"])
    st = new.st
    used, faces = prt_gl.vertex_cache_order(st.vertices, st.faces)
    tri = lambda v, f: {tuple(map(tuple, np.round(v[t], 4))) for t in f}
    assert tri(st.vertices[used], faces) == tri(st.vertices, st.faces)
    assert _cache_fetches(faces) <= 1.05 * len(used) < 0.6 * _cache_fetches(st.faces)
    monkeypatch.setattr(prt_gl, "vertex_cache_order", lambda v, f: (np.arange(len(v)), np.asarray(f, np.int32)))
    comp._renderer.make_current()
    old = shadow.ShadowLayer(st, W, H, focal=comp.focal, znear=comp.ZNEAR, zfar=comp.ZFAR)
    try:
        a_new, box_new = new.attenuation(comp._r_sfm, T_HEAD, comp._e_sfm, comp.gamma)
        a_old, box_old = old.attenuation(comp._r_sfm, T_HEAD, comp._e_sfm, comp.gamma)
    finally:
        old.delete()
    assert box_new == box_old and (a_old > 0).sum() > 100 and np.array_equal(a_new, a_old)


def test_decimate_face_names_bad_mesh_shapes() -> None:
    from facelight_torch.errors import InputError
    from facelight_torch.render.shadow import decimate_face

    with pytest.raises(InputError, match=r"vertices \(V, 3\) and faces \(F, 3\), got \(4, 2\) and \(1, 3\)"):
        decimate_face(np.zeros((4, 2)), np.array([[0, 1, 2]]), n_face=4, cache=False)
