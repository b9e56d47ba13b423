"""Assets (anchoring, errors) and the compositor (overlay where the face is, temples hidden behind the head,
light rotated into the head frame, buffers reused, inset)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.light.sh import project_directional

W = H = 320
T_HEAD = np.array([0.0, 10.0, -420.0])


@pytest.fixture(scope="module")
def comp(sfm_dir, cache_env):
    from facelight_torch.render.compositor import Compositor

    c = Compositor(W, H, shadow=False)  # the object overlay alone; its shadow on the face: tests/test_shadow.py
    yield c
    c.close()


def _light(d=(0.0, 0.0, 1.0), ambient: float = 0.3) -> np.ndarray:
    v = torch.tensor(d, dtype=torch.float64)
    sh = project_directional(v / v.norm(), 2).expand(3, -1).numpy().copy()
    sh[:, 0] += ambient
    return sh


# ---------------------------------------------------------------------------------------------------- assets


def test_unknown_asset_lists_names() -> None:
    from facelight_torch.render.assets import get_asset

    with pytest.raises(KeyError, match="nose, glasses, cap"):
        get_asset("hat")


def test_parse_ibug(sfm_dir, tmp_path) -> None:
    from facelight_torch.render.assets import parse_ibug_to_sfm
    from facelight_torch.errors import ModelFileError

    m = parse_ibug_to_sfm(sfm_dir / "ibug_to_sfm.txt")
    assert m[31] == 114 and m[9] == 33 and len(m) >= 40
    with pytest.raises(ModelFileError, match="not found"):
        parse_ibug_to_sfm(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("[landmark_mappings]\n9 = = 3\n")
    with pytest.raises(ModelFileError, match="bad.txt"):
        parse_ibug_to_sfm(bad)


def test_assets_build_and_anchor(sfm_dir) -> None:
    from facelight_torch.render.assets import ASSET_NAMES, face_anchors, get_asset, head_proxy

    a = face_anchors()
    for name in ASSET_NAMES:
        s = get_asset(name)
        assert s.name == name and s.vertices.dtype == np.float32 and s.faces.dtype == np.int32
        assert s.albedo.shape == s.vertices.shape and s.normals.shape == s.vertices.shape
        assert np.all((s.albedo >= 0) & (s.albedo <= 1))
        np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-4)
        # faces are wound to agree with the vertex normals (outward)
        v, f = s.vertices.astype(np.float64), s.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        big = np.linalg.norm(fn, axis=1) > 1e-6
        assert np.all((fn * s.normals[f].sum(axis=1)).sum(axis=1)[big] > 0)
    nose = get_asset("nose")
    c = nose.vertices.mean(axis=0)
    assert np.linalg.norm(c[:2] - a.nose_tip[:2]) < 1.0 and 5.0 < c[2] - a.nose_tip[2] < 20.0
    g = get_asset("glasses")
    for side in ("right", "left"):
        lens, eye = g.anchors[f"{side}_lens"], getattr(a, f"{side}_eye")
        assert np.linalg.norm(lens[:2] - eye[:2]) < 3.0 and 10.0 < lens[2] - eye[2] < 25.0
    # temples reach back over the ears (behind the face mask's front, outside the head)
    assert g.vertices[:, 2].min() < -100.0
    hp = head_proxy()
    mask = hp.vertices[: hp.num_face_vertices]
    back = g.vertices[(g.vertices[:, 2] < -40.0) & (g.vertices[:, 2] > -95.0)]
    assert len(back) > 50
    for p in back:  # outside the side of the face mask at the same height and depth
        near = mask[(np.abs(mask[:, 1] - p[1]) < 6) & (np.abs(mask[:, 2] - p[2]) < 6)]
        assert len(near) == 0 or np.abs(near[:, 0]).max() < abs(p[0]), p
    cap = get_asset("cap")
    assert cap.anchors["brim_tip"][2] > a.nose_tip[2] + 20.0  # the brim sticks out over the face
    assert a.brow_mid[1] + 15 < cap.anchors["front_edge"][1] < a.brow_mid[1] + 45  # on the forehead
    assert cap.vertices[:, 1].max() > hp.vertices[:, 1].max()  # the crown covers the top of the head
    assert cap.vertices[:, 2].min() < hp.vertices[:, 2].min()  # ... and the back of it


def test_asset_transfer_shadowed_by_head(sfm_dir, cache_env) -> None:
    from facelight_torch.render.assets import get_asset

    g = get_asset("glasses")
    free = g.transfer(rays=64, with_head=False)
    occ = g.transfer(rays=64)
    assert free.shape == (g.num_vertices, 9)
    # the head shadows the inner sides of the temples: ambient occlusion (DC term) drops there
    inner = (g.vertices[:, 2] < -40) & (np.sign(g.vertices[:, 0]) * g.normals[:, 0] < -0.7)
    assert inner.sum() > 20
    assert occ[inner, 0].mean() < 0.6 * free[inner, 0].mean()


def test_glasses_lens_front_sees_the_sky(sfm_dir, cache_env) -> None:
    """The front face of each lens is an open surface facing away from the head: every one of its vertices sees at
    least half the sky its centre sees (ambient transfer, DC term). The lens's edge sat inside the rim tube, so 70
    of its 98 front vertices had transfer 0 and the lens rendered black but for a bright wedge toward the temple."""
    from facelight_torch.render.assets import get_asset

    g = get_asset("glasses")
    T = g.transfer(rays=64)
    lens = np.all(np.abs(g.albedo - g.albedo[np.argmin(np.linalg.norm(g.vertices - g.anchors["right_lens"], axis=1))])
                  < 1e-6, axis=1)
    front = lens & (g.normals[:, 2] > 0.99)
    assert front.sum() == 98  # two fans of 48 rim vertices and a centre
    for side in ("right", "left"):
        c = g.anchors[f"{side}_lens"]
        mine = front & (np.sign(g.vertices[:, 0]) == np.sign(c[0]))
        centre = np.argmin(np.where(mine, np.linalg.norm(g.vertices - c, axis=1), np.inf))
        assert T[mine, 0].min() > 0.5 * T[centre, 0] > 0.3, (side, T[mine, 0].min(), T[centre, 0])


def test_cap_crown_edge_sees_the_sky(sfm_dir, cache_env) -> None:
    """The crown's bottom ring, where it meets the brim, is an open surface: every camera-facing vertex of it sees
    at least half the sky of the crown's typical front vertex (ambient transfer, DC term; the brim below may block
    up to about half the hemisphere). The brim's slab held the ring, so its rays started inside the brim: transfer 0
    and a dark band above the brim."""
    from facelight_torch.render.assets import CAP_TILT, get_asset

    cap = get_asset("cap")
    T = cap.transfer(rays=64)
    v, n = cap.vertices, cap.normals
    edge = cap.anchors["front_edge"]
    crown = np.all(np.abs(cap.albedo - cap.albedo[np.argmin(np.linalg.norm(v - edge, axis=1))]) < 1e-6, axis=1)
    pn = np.array([0.0, 1.0, -CAP_TILT]) / np.hypot(1.0, CAP_TILT)
    side = crown & (n @ pn > -0.5) & (n[:, 2] > 0.2)  # the dome's outside facing the camera, not its bottom disc
    ring = side & (np.abs((v - edge) @ pn) < 0.3)
    assert ring.sum() >= 20
    typical = np.median(T[side, 0])
    assert T[ring, 0].min() > 0.5 * typical > 0.3, (T[ring, 0].min(), typical)


# ---------------------------------------------------------------------------------------------------- compositor


def _scene(yaw: float, pitch: float = 0.0):
    from facelight_torch.face.tracking import Camera, render_mean_face, rotation_from_euler

    R = rotation_from_euler(yaw, pitch)
    return render_mean_face(Camera.for_frame(W, H), R, T_HEAD), R


def test_overlay_drawn_on_the_face(comp) -> None:
    from facelight_torch.render.assets import get_asset
    from facelight_torch.face.tracking import Camera

    frame, R = _scene(0)
    nose = get_asset("nose")
    out = comp.render(frame, R, T_HEAD, _light(), nose)
    assert out.shape == frame.shape and out.dtype == np.uint8
    u, v = Camera.for_frame(W, H).project(_ball_centre(nose, R)[None])[0]
    px = out[int(round(v)), int(round(u))].astype(int)  # BGR
    assert px[2] > 120 and px[2] > 2 * px[1] and px[2] > 2 * px[0]  # a lit red ball at the nose tip
    changed = np.any(out != frame, axis=2)
    assert changed.sum() > 300
    ys, xs = np.nonzero(changed)
    assert np.hypot(xs.mean() - u, ys.mean() - v) < 4.0  # ... and nowhere else
    assert not changed[:40].any() and not changed[:, :60].any()


@pytest.mark.parametrize("name,yaw,pitch,min_hidden", [("glasses", 85, -20, 40), ("cap", 35, -30, 2000)])
def test_parts_hidden_behind_head(comp, name: str, yaw: float, pitch: float, min_hidden: int) -> None:
    """The far temple (near profile view) and the back of the cap (seen from below) are behind the head proxy:
    not drawn over the head, while the rest of the object is."""
    from facelight_torch.render.assets import get_asset

    frame, R = _scene(yaw, pitch)
    a = get_asset(name)
    sh = _light()
    comp.occlude = False
    layer_all, _ = comp.render_layer(R, T_HEAD, sh, a)
    comp.occlude = True
    out = comp.render(frame, R, T_HEAD, sh, a)
    layer, _ = comp.render_layer(R, T_HEAD, sh, a)
    hidden = (layer_all[:, :, 3] > 128) & (layer[:, :, 3] == 0)
    assert hidden.sum() > min_hidden
    face = np.any(frame != frame[0, 0], axis=2)  # the rendered head (the background is uniform)
    assert face[hidden].mean() > 0.9  # what is hidden is where the head is
    np.testing.assert_array_equal(out[hidden], frame[hidden])  # and the head is not drawn over there
    visible = layer[:, :, 3] == 255
    assert visible.sum() > 100 and np.all(np.any(out[visible] != frame[visible], axis=1) | (layer[visible, :3] == frame[visible, ::-1]).all(axis=1))


def _to_head(sh_cam: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The caller's job (see the compositor's doc): a camera-frame light into the head frame, E(R w)."""
    from facelight_torch.light.sh import rotate_sh

    return rotate_sh(torch.as_tensor(sh_cam), torch.as_tensor(R.T)).numpy()


def _ball_centre(nose, R):
    from facelight_torch.face.head_frame import sfm_pose

    return sfm_pose(R) @ nose.anchors["center"] + T_HEAD  # the asset is built in the SFM frame


def test_light_rotated_into_head_frame(comp) -> None:
    """A light from the camera's +x (image right) brightens the right side of the ball in the image for any
    head pose: the light stays fixed in the camera frame while the head turns (the caller passes it in the head
    frame)."""
    from facelight_torch.render.assets import get_asset
    from facelight_torch.face.tracking import Camera

    nose = get_asset("nose")
    cam = Camera.for_frame(W, H)
    sh_cam = _light((1.0, 0.0, 0.3), ambient=0.05)
    for yaw in (-40, 0, 40):
        frame, R = _scene(yaw)
        comp.occlude = False
        layer, _ = comp.render_layer(R, T_HEAD, _to_head(sh_cam, R), nose)
        comp.occlude = True
        u, v = cam.project(_ball_centre(nose, R)[None])[0]
        r_px = cam.focal * 16.0 / -_ball_centre(nose, R)[2]
        row = int(round(v))
        left = layer[row, int(round(u - 0.6 * r_px)), 0].astype(int)
        right = layer[row, int(round(u + 0.6 * r_px)), 0].astype(int)
        assert right > left + 40, (yaw, left, right)


def test_yawed_head_lit_like_unyawed(comp) -> None:
    """Under one light fixed in the camera frame, the ball on a yawed head looks like the ball on the unyawed head
    (a sphere: the same camera-frame normals at the same offsets from its centre), up to the head's own shadow."""
    from facelight_torch.render.assets import get_asset
    from facelight_torch.face.tracking import Camera

    nose = get_asset("nose")
    cam = Camera.for_frame(W, H)
    sh_cam = _light((0.5, 0.4, 1.0), ambient=0.1)

    def samples(yaw, rotate=True):
        frame, R = _scene(yaw)
        comp.occlude = False
        layer, _ = comp.render_layer(R, T_HEAD, _to_head(sh_cam, R if rotate else np.eye(3)), nose)
        comp.occlude = True
        c = _ball_centre(nose, R)
        u, v = cam.project(c[None])[0]
        r = cam.focal * 16.0 / -c[2]
        offs = [(0, 0), (-0.5, 0), (0.5, 0), (0, -0.5), (0, 0.5)]
        return np.array([layer[int(round(v + dy * r)), int(round(u + dx * r)), :3] for dx, dy in offs], float)

    ref = samples(0)
    assert ref.max() > 100  # lit
    for yaw in (-30, 30):
        np.testing.assert_allclose(samples(yaw), ref, atol=16, err_msg=f"yaw {yaw}")
    # the light not put into the head frame turns with the head: the test sees it
    assert np.abs(samples(30, rotate=False) - ref).max() > 30


def test_buffers_reused_across_frames(comp) -> None:
    """Per frame only uniforms change: the asset's vertex array and buffers (PRT as static attributes) stay the
    same GL objects, and a new light still changes the picture."""
    from facelight_torch.render.assets import get_asset

    frame, R = _scene(10)
    cap = get_asset("cap")
    a = comp.render(frame, R, T_HEAD, _light((0, 1, 0.2)), cap)
    an = comp._assets["cap"]
    ids = (an.mesh.vao, an.mesh.vbo, an.mesh.ebo, comp._proxy.mesh.vao, comp._fb.fb)
    b = comp.render(frame, R, T_HEAD, _light((0, -1, 0.2)), cap)
    assert (an.mesh.vao, an.mesh.vbo, an.mesh.ebo, comp._proxy.mesh.vao, comp._fb.fb) == ids
    assert comp._assets["cap"] is an and len(comp._assets) <= 3
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 1000  # the new light reached the shader
    assert comp.last_ms["gl"] > 0


def test_bad_inputs(comp) -> None:
    from facelight_torch.render.assets import get_asset
    from facelight_torch.errors import InputError

    frame, R = _scene(0)
    with pytest.raises(InputError, match="compositor is"):
        comp.render(frame[:10], R, T_HEAD, _light(), get_asset("nose"))
    with pytest.raises(InputError, match="sh"):
        comp.render(frame, R, T_HEAD, np.zeros((2, 9)), get_asset("nose"))


def test_inset_and_lit_sphere() -> None:
    from facelight_torch.render.compositor import draw_light_inset, lit_sphere_image

    sh = _light((1.0, 0.0, 0.0), ambient=0.1)
    sp = lit_sphere_image(sh, size=32)
    assert sp.shape == (32, 32, 3)
    assert sp[16, 28].mean() > sp[16, 3].mean() + 50  # lit from image right
    frame = np.zeros((240, 320, 3), np.uint8)
    out = draw_light_inset(frame.copy(), sh, height=32, corner="top-right")
    drawn = np.any(out != 0, axis=2)
    ys, xs = np.nonzero(drawn)
    assert ys.max() < 60 and xs.min() > 320 - 120  # only in the corner
    assert drawn.sum() > 32 * 90


def _head_args(R_sfm, sh_cam):
    """The compositor's arguments (head pose, head-frame light) for an SFM-frame pose and a camera-frame light."""
    from facelight_torch.face.head_frame import head_pose
    from facelight_torch.render.compositor import light_to_head

    R = head_pose(R_sfm)
    return R, light_to_head(sh_cam, R)


def _pyrender_reference(R, t, sh, asset, gamma=None):
    """The object as plain pyrender draws it (FLAT | RGBA, vertex colours from numpy, head proxy with alpha-0
    colour as the occluder): premultiplied RGBA (H, W, 4) uint8 RGB order. Independent of the GL pass."""
    import pyrender

    from facelight_torch.render.assets import head_proxy
    from facelight_torch.render.compositor import light_to_head, release_offscreen, shade_vertices

    col = shade_vertices(asset.transfer(), asset.albedo, light_to_head(sh, R), gamma)
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(pyrender.IntrinsicsCamera(max(W, H), max(W, H), W / 2.0, H / 2.0, znear=10.0, zfar=1e4))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=False)
    rgba = np.concatenate([col, np.ones((len(col), 1), np.float32)], axis=1)
    scene.add(pyrender.Mesh([pyrender.Primitive(positions=asset.vertices, indices=asset.faces, color_0=rgba,
                                                material=mat)]), pose=M)
    hp = head_proxy()
    pm = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
    scene.add(pyrender.Mesh([pyrender.Primitive(positions=hp.vertices, indices=hp.faces,
                                                color_0=np.zeros((len(hp.vertices), 4), np.float32),
                                                material=pm)]), pose=M)
    r = pyrender.OffscreenRenderer(W, H)
    try:
        img, _ = r.render(scene, flags=pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA)
    finally:
        release_offscreen(r)
    return img


@pytest.mark.parametrize("name,yaw,pitch", [("nose", 20, 5), ("glasses", -35, 0), ("cap", 30, -10)])
def test_same_image_as_plain_pyrender(comp, name, yaw, pitch) -> None:
    """The GL pass (PRT as vertex attributes, light as a uniform, region of interest) draws the picture plain
    pyrender draws from numpy vertex colours: at most 0.5 % of the object's pixels differ by more than 2 levels
    (a tie of depth with the proxy, sub-pixel rounding), and the median difference is 0."""
    from facelight_torch.face.tracking import rotation_from_euler
    from facelight_torch.render.assets import get_asset

    a = get_asset(name)
    R = rotation_from_euler(yaw, pitch)
    sh = _light((0.4, 0.6, 0.7), ambient=0.4)
    sh[0] *= 1.2
    for gamma in (None, 2.2):
        comp.gamma = gamma
        try:
            Rh, sh_h = _head_args(R, sh)
            layer, _ = comp.render_layer(Rh, T_HEAD, sh_h, a)
        finally:
            comp.gamma = None
        ref = _pyrender_reference(R, T_HEAD, sh, a, gamma)  # R: the SFM-frame pose, sh: camera frame
        obj = (ref[:, :, 3] > 0) | (layer[:, :, 3] > 0)
        assert obj.sum() > 500
        d = np.abs(layer.astype(int) - ref.astype(int)).max(axis=2)[obj]
        assert np.median(d) == 0 and (d > 2).mean() < 0.005, (name, gamma, (d > 2).mean(), d.max())


def test_vertex_colours_match_numpy_prt(comp) -> None:
    """Pixels at visible vertices of the nose ball carry ``albedo * (T . E_head)`` computed in numpy (the
    shader's dot product against an independent evaluation): median under 1.5 levels; the tail (95th percentile
    under 10 levels, on the steep red slope of the small ball) is the 4x MSAA resolve, whose samples around a
    vertex fall into the neighbouring triangles."""
    from facelight_torch.face.tracking import Camera, rotation_from_euler
    from facelight_torch.render.assets import get_asset
    from facelight_torch.light.sh import rotate_sh

    a = get_asset("nose")
    R = rotation_from_euler(15, 0)
    sh = _light((1.0, 0.3, 0.5), ambient=0.2)
    comp.occlude = False
    try:
        Rh, sh_h = _head_args(R, sh)
        layer, _ = comp.render_layer(Rh, T_HEAD, sh_h, a)
    finally:
        comp.occlude = True
    e_head = rotate_sh(torch.from_numpy(sh), torch.from_numpy(R.T)).numpy()  # the light in the asset's frame
    expect = np.clip(a.albedo * np.einsum("vk,ck->vc", a.transfer().astype(np.float64), e_head), 0, 1) * 255
    p = a.vertices @ R.T + T_HEAD
    facing = (a.normals @ R.T * -p / np.linalg.norm(p, axis=1, keepdims=True)).sum(1) > 0.5
    uv = Camera.for_frame(W, H).project(p)
    ij = np.floor(uv).astype(int)  # pixel (i, j) covers [i, i + 1) x [j, j + 1), centre + 0.5 (CONVENTIONS.md)
    centred = np.abs(uv - ij - 0.5).max(axis=1) < 0.25  # the vertex lies near a pixel centre
    ok = facing & centred & (ij[:, 0] > 0) & (ij[:, 0] < W) & (ij[:, 1] > 0) & (ij[:, 1] < H)
    img = layer[:, :, :3].astype(float)
    gy, gx = np.gradient(img, axis=(0, 1))  # the picture's own slope moves the pixel centre to the vertex
    r, c = ij[ok, 1], ij[ok, 0]
    off = uv[ok] - ij[ok] - 0.5
    px = img[r, c] + gx[r, c] * off[:, :1] + gy[r, c] * off[:, 1:]
    assert ok.sum() > 10 and np.all(layer[ij[ok, 1], ij[ok, 0], 3] == 255)
    err = np.abs(px - expect[ok])
    assert np.median(err) < 1.5 and np.percentile(err, 95) < 10.0, (np.median(err), np.percentile(err, 95))


def test_light_to_head_matches_torch_rotation() -> None:
    """The per-frame numpy rotation (rotate_sh_np) equals light.sh.rotate_sh, and a light from the camera's
    +x seen by a head turned 90 deg to its left is on the head's +z."""
    from facelight_torch.face.tracking import rotation_from_euler
    from facelight_torch.light.sh import optimal_linear_direction, rotate_sh
    from facelight_torch.render.compositor import light_to_head

    rng = np.random.default_rng(1)
    for yaw, pitch, roll in ((30, -20, 10), (-80, 40, 0), (0, 0, 0)):
        R = rotation_from_euler(yaw, pitch, roll)
        s = rng.normal(size=(3, 9))
        ref = rotate_sh(torch.from_numpy(s), torch.from_numpy(R.T)).numpy()
        np.testing.assert_allclose(light_to_head(s, R), ref, atol=1e-12)
    R = rotation_from_euler(90, 0)
    e = light_to_head(_light((1.0, 0.0, 0.0), ambient=0.0), R)
    d = optimal_linear_direction(torch.from_numpy(e[0])).numpy()
    np.testing.assert_allclose(np.abs(d), [0.0, 0.0, 1.0], atol=1e-9)


def test_projection_matrix_is_pyrenders():
    """prt_gl.projection_matrix (no pyrender import) equals pyrender's IntrinsicsCamera matrix (the reference)."""
    import pyrender

    from facelight_torch.render.prt_gl import projection_matrix

    for fx, fy, cx, cy, w, h in ((640.0, 640.0, 320.0, 240.0, 640, 480), (500.0, 480.0, 100.5, 37.25, 256, 200)):
        ref = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=10.0, zfar=1e4).get_projection_matrix(w, h)
        assert np.array_equal(projection_matrix(fx, fy, cx, cy, w, h, 10.0, 1e4), ref)


@pytest.mark.parametrize("name", ["nose", "glasses", "cap"])
def test_proxy_culling_changes_no_pixel(comp, name) -> None:
    """The head proxy drawn whole (every cluster, no face culled; the depth test decides) and culled (frustum,
    screen boxes, separating planes: prt_gl.SeparatingPlanes; the closed skull's back faces) give the same
    pixels, over random poses far beyond the demo's;
    the planes never add proxy triangles, and cut the glasses' (frontal head) to under half."""
    from facelight_torch.face.tracking import Camera, render_mean_face, rotation_from_euler
    from facelight_torch.render.assets import get_asset

    a = get_asset(name)
    px = comp._proxy
    culled_select, first_closed = px.select, px.first_closed
    assert 0 < first_closed < len(px.radii)  # the skull's clusters come last
    rng = np.random.default_rng(7)
    cam = Camera.for_frame(W, H)
    try:
        for i in range(16):
            R = rotation_from_euler(*rng.uniform([-80, -40, -20], [80, 40, 20]))
            t = np.array([*rng.uniform(-40, 40, 2), -rng.uniform(330, 700)])
            frame = render_mean_face(cam, R, t)
            sh = _light(rng.normal(size=3))
            px.select, px.first_closed = culled_select, first_closed
            culled = comp.render(frame, R, t, sh, a)
            px.select = lambda *args, **kw: np.ones(len(px.radii), bool)
            px.first_closed = len(px.radii)  # nothing drawn with back faces culled
            whole = comp.render(frame, R, t, sh, a)
            assert np.array_equal(culled, whole), (name, i)
        px.select, px.first_closed = culled_select, first_closed
        frame, R = _scene(0)
        comp.render(frame, R, T_HEAD, _light(), a)
        with_planes = px.drawn
        an = comp._assets[name]
        planes, an.planes = an.planes, None
        comp.render(frame, R, T_HEAD, _light(), a)
        an.planes = planes
        assert with_planes <= px.drawn and (name != "glasses" or with_planes < 0.5 * px.drawn), (with_planes, px.drawn)
    finally:
        px.select, px.first_closed = culled_select, first_closed


def test_separating_planes_two_squares() -> None:
    """A square at z = 0 (the occluder, one cluster) and one at z = 10 (the object): from a camera in front
    (z > 10) the back square cannot hide the front one; from behind it can."""
    from facelight_torch.render.prt_gl import ClusteredMesh, EGLContext, SeparatingPlanes

    sq = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    ctx = EGLContext()
    try:
        mesh = ClusteredMesh(sq, f, clusters=1)
        pl = SeparatingPlanes.build(mesh, sq + [0, 0, 10], f, np.zeros(2, np.int64))
        assert pl.separated(np.array([0.0, 0.0, 500.0]), np.array([0])).all()
        assert pl.separated(np.array([300.0, 0.0, 100.0]), np.array([0])).all()
        assert not pl.separated(np.array([0.0, 0.0, -500.0]), np.array([0])).any()
        mesh.delete()
    finally:
        ctx.release()


def test_read_back_composites_on_another_thread(comp) -> None:
    """Two frames queued, both read back on the GL thread, composited later on another thread (as the video
    loop's encoder thread does): the same pixels as render_into of each frame on its own."""
    import threading

    from facelight_torch.render.assets import get_asset

    glasses = get_asset("glasses")
    scenes = [_scene(0), _scene(1)]
    want = [comp.render_into(f.copy(), R, T_HEAD, _light((0.3, 0.5, 0.8)), glasses) for f, R in scenes]
    for f, R in scenes:
        comp.submit(R, T_HEAD, _light((0.3, 0.5, 0.8)), glasses)
    applies = [comp.read_back(), comp.read_back()]
    got = [f.copy() for f, _ in scenes]
    th = threading.Thread(target=lambda: [a(g) for a, g in zip(applies, got)])
    th.start()
    th.join()
    for g, w, (f, _) in zip(got, want, scenes):
        assert np.array_equal(g, w) and not np.array_equal(g, f)
    assert comp.read_back()(got[0]) is got[0]  # nothing queued: unchanged
