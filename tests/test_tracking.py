"""Head tracking: camera model and frame conversion, pose on renders of known pose, stills of Yale B."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.errors import InputError


def test_camera_project_ray_roundtrip() -> None:
    from facelight_torch.face.tracking import Camera

    cam = Camera.for_frame(640, 480)
    assert cam.focal == 640 and (cam.cx, cam.cy) == (320, 240)
    p = np.array([[0.0, 0.0, -500.0], [50.0, 20.0, -400.0]])
    uv = cam.project(p)
    np.testing.assert_allclose(uv[0], [320, 240])
    assert uv[1, 0] > 320 and uv[1, 1] < 240  # x right, y up -> row decreases
    d = cam.ray(uv)
    np.testing.assert_allclose(d, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-9)
    with pytest.raises(InputError, match="focal"):
        Camera.for_frame(10, 10, focal=-1)


def test_euler_roundtrip() -> None:
    from facelight_torch.face.tracking import euler_angles, rotation_from_euler

    for ang in [(10, -5, 3), (-40, 20, -7), (0, 0, 0)]:
        R = rotation_from_euler(*ang)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(euler_angles(R), ang, atol=1e-9)
    # yaw > 0 turns the face normal (+z of the head) toward image right (+x)
    assert (rotation_from_euler(30, 0) @ [0, 0, 1])[0] > 0


def test_solve_pose_synthetic_points(sfm_dir) -> None:
    """Exact projections of the template recover the pose (checks the OpenCV <-> facelight conversion)."""
    from facelight_torch.face.tracking import Camera, load_template, rotation_from_euler, solve_pose

    tpl = load_template().astype(np.float64)
    cam = Camera.for_frame(480, 480)
    R = rotation_from_euler(25, -10, 5)
    t = np.array([15.0, -20.0, -550.0])
    uv = cam.project(tpl @ R.T + t)
    R2, t2, err = solve_pose(uv, tpl, cam)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, t, atol=1e-3)
    assert err < 1e-3
    R3, t3, _ = solve_pose(uv + 0.3, tpl, cam, guess=(R2, t2))  # iterative refinement from a guess
    assert np.abs(R3 - R).max() < 0.01


def test_template_lies_on_the_mean_face(sfm_dir) -> None:
    from facelight_torch.synth.facemodel import FaceModel
    from facelight_torch.face.tracking import load_template

    fm = FaceModel.load(sfm_dir)
    tpl = load_template()
    assert tpl.shape == (468, 3) and tpl.dtype == np.float32
    # distance to the nearest mesh vertex (an upper bound of the distance to the surface; edges are ~2-6 mm)
    d = np.linalg.norm(tpl[:, None, :] - fm.mean[None, :, :], axis=2).min(axis=1)
    # (per-coordinate medians of hits from several views sit slightly off the surface where it is curved)
    assert np.median(d) < 2.5 and np.percentile(d, 95) < 5.0 and d.max() < 12.0, (np.median(d), d.max())
    # FaceMesh landmark 1 is the nose tip, 33 / 263 the eye corners (subject's right / left)
    assert abs(tpl[1, 0]) < 3 and tpl[1, 2] > -5
    assert tpl[33, 0] < -35 and tpl[263, 0] > 35


@pytest.mark.parametrize("yaw,pitch", [(0, 0), (25, 0), (-20, 8), (0, -12)])
def test_pose_on_rendered_face(sfm_dir, yaw: float, pitch: float) -> None:
    from facelight_torch.face.tracking import Camera, HeadTracker, euler_angles, render_mean_face, rotation_from_euler

    from facelight_torch.face.head_frame import head_pose

    from facelight_torch.face.head_frame import head_points
    from facelight_torch.face.tracking import load_template

    cam = Camera.for_frame(480, 480)
    R = head_pose(rotation_from_euler(yaw, pitch))  # (yaw, pitch) of the SFM mask; the tracker reads head frame
    t = np.array([0.0, -10.0, -520.0])
    img = render_mean_face(cam, R, t)
    # the landmarks and PnP, with the template of the rendered face itself (the SFM mean's ray-cast landmarks)
    with HeadTracker(template=head_points(load_template(key="mean_face"))) as tr:
        results = [tr.update(img) for _ in range(6)]
    assert all(r is not None for r in results)
    res = results[-1]
    assert res.landmarks.shape == (468, 2) and res.rotation.shape == (3, 3) and res.translation.shape == (3,)
    np.testing.assert_allclose(res.rotation @ res.rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(res.rotation) > 0
    err = euler_angles(res.rotation) - euler_angles(R)
    assert np.all(np.abs(err) < 4.0), err
    assert np.linalg.norm(res.translation - t) < 35.0  # mm, mostly depth at 0.5 m
    assert res.reprojection_error_px < 3.0
    # still frames after the tracker settles: almost no jitter
    ang = np.array([euler_angles(r.rotation) for r in results[3:]])
    assert ang.std(axis=0).max() < 0.5
    # the default tracker fits the canonical face (another face than the SFM mean): yaw and roll as above, the
    # pitch with the shape's bias (measured +1.9..+7.4 deg at these poses)
    with HeadTracker() as tr:
        res = [tr.update(img) for _ in range(6)][-1]
    err = euler_angles(res.rotation) - euler_angles(R)
    assert abs(err[0]) < 4.0 and abs(err[2]) < 4.0 and -2.0 < err[1] < 9.0, err
    assert np.linalg.norm(res.translation - t) < 35.0 and res.reprojection_error_px < 3.0


def test_smoothing_and_reset(sfm_dir) -> None:
    from facelight_torch.face.tracking import Camera, HeadTracker, euler_angles, render_mean_face, rotation_from_euler

    cam = Camera.for_frame(400, 400)
    a = render_mean_face(cam, rotation_from_euler(0, 0), np.array([0.0, -10.0, -450.0]))
    b = render_mean_face(cam, rotation_from_euler(5, 0), np.array([0.0, -10.0, -450.0]))
    with HeadTracker(smoothing=0.5) as tr:
        for _ in range(5):
            ra = tr.update(a)
        rb = tr.update(b)
        yaw_a, yaw_b = euler_angles(ra.rotation)[0], euler_angles(rb.rotation)[0]
        assert yaw_a < yaw_b < yaw_a + 4.0  # half way to the new ~5 degree pose
        assert tr.update(np.full((400, 400, 3), 128, np.uint8)) is None  # no face: None and the filter resets
    with pytest.raises(InputError, match="smoothing"):
        HeadTracker(smoothing=1.0)


def test_yale_still_face(yale_dir, sfm_dir) -> None:
    """A still frontal Yale B face under changing light: tracked on most frames, near-frontal, bounded jitter."""
    import cv2

    from facelight_torch.face.tracking import HeadTracker, euler_angles

    files = sorted((yale_dir / "yaleB01").glob("*.pgm"))[:16]
    if not files:
        pytest.skip(f"no images in {yale_dir / 'yaleB01'}")
    angles = []
    with HeadTracker(focal=1000.0) as tr:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            r = tr.update(img)
            if r is not None:
                angles.append(euler_angles(r.rotation))
    a = np.array(angles)
    assert len(a) >= 0.8 * len(files)
    assert np.all(np.abs(a.mean(axis=0)) < 20.0)
    assert np.all(a.std(axis=0) < 8.0)


def _paste(name: str):
    """(scale, x offset, y offset) that video_variant applies to a 512-px clip frame (restated from the variant
    table, not from the tracker)."""
    from facelight_torch.face.tracking import VIDEO_VARIANTS

    (W, H), side, where = VIDEO_VARIANTS[name]
    if where == "centre":
        y, x = (H - side) // 2, (W - side) // 2
    else:
        y, x = int(0.3 * (H - side)), int(0.7 * (W - side))
    return side / 512.0, x, y


@pytest.fixture(scope="module")
def clip_reference(studio_frames):
    """FaceMesh (static, on the clip frame itself) landmarks of the studio frames: the reference."""
    import cv2
    import mediapipe as mp

    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1) as m:
        ref = []
        for f in studio_frames:
            r = m.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
            ref.append(np.array([(p.x * 512, p.y * 512) for p in r.multi_face_landmarks[0].landmark]))
    return ref


@pytest.mark.parametrize("name", ["640x480 pillarbox", "640x360 letterbox", "480x640 portrait", "1280x720 letterbox",
                                  "1920x1080 letterbox", "640x360 60px face", "1920x1080 small face"])
def test_every_frame_size_finds_the_face(studio_frames, clip_reference, name) -> None:
    """Real frames at every size (and with a small face): the face is found in every frame, and the landmarks,
    mapped through the known paste transform back to the clip, sit where FaceMesh puts them on the clip itself."""
    from facelight_torch.face.tracking import HeadTracker, video_variant

    s, ox, oy = _paste(name)
    with HeadTracker() as tr:
        res = [tr.update(video_variant(f, name)) for f in studio_frames]
        assert all(r is not None for r in res), [r is None for r in res]
        if "small" in name or "60px" in name:
            assert tr.finder.identity[2] * tr.finder.frame_mesh.view_for(video_variant(studio_frames[0], name)).sx \
                < tr.finder.small_face  # followed on a crop
    for r, ref in zip(res[2:], clip_reference[2:]):
        back = (r.landmarks - [ox, oy]) / s
        err = np.linalg.norm(back - ref, axis=1).mean()
        # on a 512 px clip with a ~260 px face: a few px where the face is small in the variant
        assert err < (4.0 if s >= 0.3 else 12.0), (name, err)


def test_detector_finds_a_small_face_in_1080p(studio_frames) -> None:
    """A ~100 px face in a 1920x1080 frame is ~35 px in the downscaled view, too small for FaceMesh's own
    detector: the full-range detector proposes it and FaceMesh runs on a crop."""
    from facelight_torch.face.tracking import HeadTracker, video_variant

    with HeadTracker() as tr:
        r = tr.update(video_variant(studio_frames[0], "1920x1080 small face"))
        assert r is not None and tr.last_source.startswith("detector")
        r = tr.update(video_variant(studio_frames[1], "1920x1080 small face"))
        assert r is not None and tr.last_source.startswith("crop")


def test_follows_the_largest_of_two_faces(studio_frames) -> None:
    """Two people: the tracker takes the larger face at the start and stays on it."""
    import cv2

    from facelight_torch.face.tracking import HeadTracker

    with HeadTracker() as tr:
        for f in studio_frames[:8]:
            frame = np.full((480, 853, 3), 40, np.uint8)
            frame[120:120 + 200, 40:240] = cv2.resize(f, (200, 200), interpolation=cv2.INTER_AREA)  # small, left
            frame[20:20 + 440, 380:820] = cv2.resize(f, (440, 440), interpolation=cv2.INTER_AREA)  # large, right
            r = tr.update(frame)
            assert r is not None and r.landmarks[:, 0].mean() > 380, r.landmarks[:, 0].mean()


def test_view_mapping_is_exact() -> None:
    """View.to_image inverts the picture a view renders: a bright dot lands where the mapping says."""
    from facelight_torch.face.landmarks import View

    img = np.zeros((1080, 1920), np.uint8)
    img[600:606, 900:906] = 255  # a 6x6 dot, centre (903, 603) in pixel-edge coordinates
    for v in (View.for_image(1080, 1920), View.crop(950.0, 580.0, 200.0, 320)):
        pic = v.render(img)[:, :, 0].astype(np.float64)
        ys, xs = np.nonzero(pic > 0)
        w = pic[ys, xs]
        c = np.array([[np.sum(w * (xs + 0.5)) / w.sum(), np.sum(w * (ys + 0.5)) / w.sum(), 0.0]])
        np.testing.assert_allclose(v.to_image(c)[0, :2], [903.0, 603.0], atol=0.25)
    canvas = View.for_image(192, 168)
    assert canvas.kind == "canvas" and (canvas.width, canvas.height) == (640, 576)  # 1.5x crop, half-size margins
    assert View.for_image(360, 640).kind == "frame" and View.for_image(360, 640).sx == 1.0


def test_half_lit_yale_faces_found_where_plain_facemesh_is_not(yale_dir) -> None:
    """Grazing-light Yale B images that FaceMesh alone misses: the finder (tone-mapped retries, detector crop,
    PnP-residual check) finds them, and its landmarks sit where FaceMesh puts them on the same still head under
    frontal light (the median over those images, an independent reference)."""
    import cv2

    from facelight_torch.face.finder import FaceFinder, face_box, pnp_check
    from facelight_torch.face.landmarks import FaceLandmarker
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, tracker_template

    d = yale_dir / "yaleB15"
    hard = [d / f"yaleB15_P00A{a}.pgm" for a in ("+110E+15", "-110E+15", "+120E+00", "-120E+00")]
    easy = sorted(d.glob("yaleB15_P00A+0[01]*.pgm"))[:8]
    if not all(p.is_file() for p in hard) or len(easy) < 4:
        pytest.skip(f"the yaleB15 images of this test are not in {d}")
    read = lambda p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)  # noqa: E731
    with FaceLandmarker(static_image_mode=True) as lm:
        ref = np.median([p[:, :2] for p in (lm.detect(read(f)) for f in easy) if p is not None], axis=0)
        plain_missed = [f for f in hard if lm.detect(read(f)) is None]
    assert plain_missed, "plain FaceMesh now finds these faces; pick harder images"
    check = pnp_check(tracker_template(), Camera.for_frame(168, 192, 1000.0), PNP_LANDMARKS)
    size = face_box(ref)[2]
    with FaceFinder(static_image_mode=True) as ff:
        for f in plain_missed:
            found = ff.find(read(f), check)
            assert found is not None, f.name
            err = np.linalg.norm(found.landmarks[:, :2] - ref, axis=1).mean() / size
            assert err < 0.08, (f.name, found.source, err)


def test_pnp_check_rejects_what_is_not_a_face() -> None:
    """The template projected at a known pose passes the residual check with its pose; the same points with the
    mouth moved onto the forehead (a face-shaped set that no head makes) are rejected."""
    from facelight_torch.face.finder import pnp_check
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, rotation_from_euler, tracker_template

    tpl = tracker_template()
    cam = Camera.for_frame(640, 480)
    R = rotation_from_euler(15, -5, 3)
    t = np.array([10.0, -5.0, -600.0])
    uv = cam.project(tpl @ R.T + t)
    check = pnp_check(tpl, cam, PNP_LANDMARKS)
    info = check(np.c_[uv, np.zeros(len(uv))])
    assert info is not None
    np.testing.assert_allclose(info[0], R, atol=1e-5)
    bad = uv.copy()
    low = bad[:, 1] > np.median(bad[:, 1])
    bad[low, 1] -= 0.6 * np.ptp(bad[:, 1])  # lower half of the face folded up over the upper half
    assert check(np.c_[bad, np.zeros(len(bad))]) is None


def _demo_frames(n: int) -> list[np.ndarray]:
    import av

    from facelight_torch.synth.recording import DEMO_DIR

    with av.open(str(DEMO_DIR / "demo.mp4")) as c:
        return [f.to_ndarray(format="bgr24") for _, f in zip(range(n), c.decode(video=0))]


def test_landmarker_gives_facemesh_process_landmarks() -> None:
    """FaceLandmarker reads the graph's serialised landmarks itself (no ``process()``, shared read-only
    pictures): through a video of the bundled recording the landmarks equal, bit for bit, those of mediapipe's
    own ``FaceMesh.process`` in the same mode and thresholds, read field by field from its protobuf messages."""
    import cv2

    from facelight_torch.face.landmarks import FaceLandmarker, mediapipe_solution

    frames = _demo_frames(12)
    ref = []
    with mediapipe_solution("face_mesh").FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False,
                                                  min_detection_confidence=0.2, min_tracking_confidence=0.01) as m:
        for f in frames:
            r = m.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
            ref.append(np.array([(p.x * 640, p.y * 480, p.z * 640) for p in r.multi_face_landmarks[0].landmark],
                                np.float32))
    with FaceLandmarker(static_image_mode=False) as lm:
        got = [lm.detect(f) for f in frames]
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g, r)
    with FaceLandmarker(static_image_mode=True) as lm:  # no face: None
        assert lm.detect(np.full((480, 640, 3), 90, np.uint8)) is None


def test_landmark_array_reads_any_landmark_list() -> None:
    """The numpy read of the plain 17-byte records and the protobuf fallback (records with visibility set)."""
    from mediapipe.framework.formats import landmark_pb2

    from facelight_torch.face.landmarks import NUM_LANDMARKS, _landmark_array

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(NUM_LANDMARKS, 3)).astype(np.float32)
    for vis in (False, True):
        m = landmark_pb2.NormalizedLandmarkList()
        for x, y, z in xyz.tolist():
            p = m.landmark.add(x=x, y=y, z=z)
            if vis:
                p.visibility = 0.5
        np.testing.assert_array_equal(_landmark_array(m.SerializeToString()), xyz)


def test_pose_residual_is_the_projected_rms() -> None:
    """solve_pose's RMS reprojection error (its own projection) equals the RMS of cv2.projectPoints' pixels."""
    import cv2

    from facelight_torch.face.tracking import CV_FLIP, Camera, rotation_from_euler, solve_pose, tracker_template

    cam = Camera.for_frame(640, 480)
    tpl = tracker_template()
    rng = np.random.default_rng(1)
    for yaw, pitch in [(0, 0), (25, -10), (-35, 15)]:
        R, t = rotation_from_euler(yaw, pitch), np.array([5.0, -10.0, -520.0])
        uv = cam.project(tpl @ R.T + t) + rng.normal(scale=1.5, size=(len(tpl), 2))
        R2, t2, err = solve_pose(uv, tpl, cam)
        rv, _ = cv2.Rodrigues(CV_FLIP @ R2)
        proj, _ = cv2.projectPoints(tpl.reshape(-1, 1, 3), rv, CV_FLIP @ t2, cam.K, np.zeros(4))
        ref = float(np.sqrt(((proj[:, 0] - uv) ** 2).sum(axis=1).mean()))
        assert abs(err - ref) <= 1e-9 * ref and 1.0 < err < 3.0, (err, ref)


def test_pose_matrix_names_bad_shapes():
    from facelight_torch.errors import InputError
    from facelight_torch.face.tracking import pose_matrix

    with pytest.raises(InputError, match=r"rotation \(3, 3\) and translation \(3,\), got \(2, 2\) and \(3,\)"):
        pose_matrix(np.eye(2), np.zeros(3))
