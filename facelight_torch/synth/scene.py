"""Everything random about one synthetic image (a :class:`Scene`): expression, pose, framing, lights, environment,
camera response and noise levels, drawn deterministically from the data set's seed and the image index.

Determinism: image ``i`` draws from ``SeedSequence(seed, spawn_key=(1, i))`` and identity ``j`` from
``(0, j)`` (:func:`scene_rng`), so an image depends only on the config and seed, not on the worker count or order.

Light set-ups: one of the 64 Yale B directions, a random direction over the whole sphere (including behind the
head) or two or three lights at once, plus a smooth environment given by degree-2 SH (a constant and broad lobes);
optional coloured lights. Intensities are in scene units where a white Lambertian surface facing a light of
intensity 1 is 1 / pi.

Example:
    >>> sc = sample_scene(SyntheticConfig(seed=1), 0, num_expressions=6)
    >>> sc.light_dirs.shape[1], sc.env_sh.shape
    (3, (3, 25))
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from facelight_torch.light.core import UNIFORM_SH0
from facelight_torch.synth.config import LightConfig, SyntheticConfig
from facelight_torch.synth.shading import NUM_SH, clamped_cosine_np, sh_basis_np
from facelight_torch.synth.skin import LUMA

__all__ = ["YALE_AZEL", "MAX_LIGHTS", "Scene", "scene_rng", "sample_scene", "lobe_sh", "environment_sh"]

MAX_LIGHTS = 3

#: The 64 light directions of the Extended Yale B database (azimuth, elevation in degrees).
YALE_AZEL: tuple[tuple[int, int], ...] = (
    (0, 0), (0, 20), (0, 45), (0, 90), (0, -20), (0, -35), (5, 10), (5, -10), (10, 0), (10, -20), (15, 20),
    (20, 10), (20, -10), (20, -40), (25, 0), (35, 15), (35, 40), (35, 65), (35, -20), (50, 0), (50, -40),
    (60, 20), (60, -20), (70, 0), (70, 45), (70, -35), (85, 20), (85, -20), (95, 0), (110, 15), (110, 40),
    (110, 65), (110, -20), (120, 0), (130, 20), (-5, 10), (-5, -10), (-10, 0), (-10, -20), (-15, 20),
    (-20, 10), (-20, -10), (-20, -40), (-25, 0), (-35, 15), (-35, 40), (-35, 65), (-35, -20), (-50, 0),
    (-50, -40), (-60, 20), (-60, -20), (-70, 0), (-70, 45), (-70, -35), (-85, 20), (-85, -20), (-95, 0),
    (-110, 15), (-110, 40), (-110, 65), (-110, -20), (-120, 0), (-130, 20),
)


@dataclass
class Scene:
    """All random choices of one image (drawn by :meth:`FaceRenderer.sample_scene`, editable before rendering).

    Array attributes: ``expression`` (6,) blendshape weights, ``pose`` (3,) yaw, pitch, roll in degrees,
    ``eye_px`` (2,) target pixel of the eye centre, ``light_dirs`` (k, 3) unit directions toward the lights and
    ``light_rgb`` (k, 3) their intensities (scene units), ``env_sh`` (3, 25) environment radiance SH (bands 0-2
    used), ``white_balance`` (3,) RGB gains, ``background`` (3,) linear level.
    """

    index: int
    identity: int
    expression: np.ndarray  # (6,)
    pose: np.ndarray  # (3,) yaw, pitch, roll degrees
    scale: float  # inter-ocular distance factor
    eye_px: np.ndarray  # (2,) target pixel of the eye centre
    light_dirs: np.ndarray  # (k, 3)
    light_rgb: np.ndarray  # (k, 3) scene units
    env_sh: np.ndarray  # (3, 25) scene units (bands 0-2 used)
    exposure_target: float
    exposure_jitter: float  # log gain
    white_balance: np.ndarray  # (3,)
    gamma: float
    shot_noise: float
    read_noise: float
    jpeg_quality: int  # 0 = no JPEG
    background: np.ndarray  # (3,) linear level
    background_seed: int
    noise_seed: int
    face_width_px: float = 0.0  # full-frame framing: the face's width in px (0 = the Yale-like framing)
    textured_background: bool = False
    occluder_seed: int = 0
    occluders: tuple[str, ...] = ()  # of "hair", "hand", "microphone" (drawn in this order)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _tint(rng: np.random.Generator, amount: float) -> np.ndarray:
    c = np.clip(1.0 + amount * rng.standard_normal(3), 0.2, None)
    return c / float(c @ LUMA)


def lobe_sh(direction: np.ndarray, degree: int = 2) -> np.ndarray:
    """Radiance SH (K,) of ``max(w . u, 0)`` for a unit direction ``u`` (3,), truncated to ``degree`` (its
    coefficients are ``A_l Y_lm(u)``).

    Example:
        >>> lobe_sh(np.array([0.0, 0.0, 1.0]), 1).round(4)          # pi Y00, (2 pi / 3) c z
        array([0.8862, 0.    , 1.0233, 0.    ])
    """
    return clamped_cosine_np(degree) * sh_basis_np(direction, degree)



def scene_rng(seed: int, kind: int, index: int) -> np.random.Generator:
    """The generator of stream ``kind`` (0 = identity, 1 = image, 2 = the image's full-frame extras: framing,
    textured background, occluders) and item ``index`` of a data set's ``seed``. The extras have their own stream
    so that configs without them draw exactly what they drew before they existed.

    Example:
        >>> scene_rng(0, 1, 5).random() == scene_rng(0, 1, 5).random() != scene_rng(0, 2, 5).random()
        True
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(kind, int(index))))


def sample_scene(cfg: SyntheticConfig, index: int, num_expressions: int) -> Scene:
    """Draw the random choices of image ``index`` (deterministic in ``cfg.seed`` and ``index``).

    Args:
        cfg: the data set's config.
        index: global image index.
        num_expressions: number of blendshapes of the face model (the length of ``Scene.expression``).
    """
    rng = scene_rng(cfg.seed, 1, index)
    f, lc, cc = cfg.face, cfg.light, cfg.camera
    expr = np.zeros(num_expressions)
    if rng.random() < f.expression_prob and len(expr):
        k = int(rng.integers(1, 3))
        idx = rng.choice(len(expr), size=min(k, len(expr)), replace=False)
        expr[idx] = rng.uniform(0, f.expression_max, len(idx))
    pose = rng.uniform(-1, 1, 3) * np.array([f.yaw_deg, f.pitch_deg, f.roll_deg])
    scale = float(np.exp(rng.normal(0, cc.scale_jitter)))
    eye_px = np.asarray(cc.eye_center_px, np.float64) + rng.normal(0, cc.shift_jitter_px, 2)
    probs = np.array([lc.yale_prob, lc.sphere_prob, lc.multi_prob], np.float64)
    if lc.environment_prob > 0:
        probs = np.append(probs, lc.environment_prob)
    mode = int(rng.choice(len(probs), p=probs / probs.sum()))
    main = rng.uniform(*lc.intensity_range)
    if mode == 3:
        dirs = np.zeros((0, 3))
        ints = np.zeros(0)
    elif mode == 0:
        from facelight_torch.yale import yale_direction  # numpy (light.sh's azel_to_direction would import torch)

        az, el = YALE_AZEL[int(rng.integers(len(YALE_AZEL)))]
        dirs = yale_direction(float(az), float(el)).reshape(1, 3)
        ints = np.array([main])
    elif mode == 1:
        dirs = _unit(rng, 1)
        ints = np.array([main])
    else:
        k = int(rng.integers(2, MAX_LIGHTS + 1))
        dirs = _unit(rng, k)
        ints = np.concatenate([[main], main * rng.uniform(*lc.secondary_range, k - 1)])
    coloured = lc.coloured and cc.colour
    cols = np.stack([_tint(rng, lc.tint) if coloured else np.ones(3) for _ in range(len(dirs))]) if len(dirs) \
        else np.zeros((0, 3))
    env = np.zeros((3, NUM_SH))
    if mode == 3:
        env = environment_sh(rng, lc, main, coloured)
    elif rng.random() < lc.env_prob:
        amb = rng.uniform(*lc.ambient_range) * main
        c0 = amb / np.pi  # uniform radiance whose irradiance is amb
        n_lobes = int(rng.integers(0, lc.env_lobes_max + 1))
        for _ in range(n_lobes):
            b = rng.uniform(*lc.lobe_range) * main / np.pi
            col = _tint(rng, lc.tint) if coloured else np.ones(3)
            env[:, :9] += b * col[:, None] * lobe_sh(_unit(rng, 1)[0])[None]
            c0 += 0.04 * b  # keeps the truncated lobe's negative part (-0.04 b) covered
        env[:, 0] += c0 * UNIFORM_SH0 * (_tint(rng, lc.tint * 0.5) if coloured else np.ones(3))
    wb = np.ones(3)
    if cc.colour:
        wb = np.exp(rng.normal(0, cc.white_balance_jitter, 3))
        wb /= float(wb @ LUMA)
    jpeg = int(rng.integers(cc.jpeg_quality_range[0], cc.jpeg_quality_range[1] + 1)) if rng.random() < cc.jpeg_prob else 0
    bg = rng.uniform(*cc.background_range) * (_tint(rng, 0.2) if cc.colour else np.ones(3))
    extras = _frame_extras(cfg, index, pose, eye_px) if _has_extras(cfg) else {}
    return Scene(
        index=int(index), identity=int(index) // cfg.images_per_identity, expression=expr, pose=pose,
        scale=scale, eye_px=eye_px, light_dirs=dirs, light_rgb=ints[:, None] * cols, env_sh=env,
        exposure_target=float(rng.uniform(*cc.exposure_target_range)),
        exposure_jitter=float(rng.normal(0, cc.exposure_jitter)), white_balance=wb,
        gamma=float(rng.uniform(*cc.gamma_range)), shot_noise=float(rng.uniform(*cc.shot_noise_range)),
        read_noise=float(rng.uniform(*cc.read_noise_range)), jpeg_quality=jpeg, background=bg,
        background_seed=int(rng.integers(2 ** 31)), noise_seed=int(rng.integers(2 ** 31)), **extras,
    )


def environment_sh(rng: np.random.Generator, lc: "LightConfig", main: float, coloured: bool) -> np.ndarray:
    """An environment-only light (3, NUM_SH): a main broad lobe of irradiance ``main`` (a window, the sky),
    ``lc.environment_lobes_range`` weaker lobes (``lc.secondary_range`` of it) and the ambient part
    (``lc.ambient_range``), degree-2 SH.

    Example:
        >>> from facelight_torch.synth.config import LightConfig
        >>> e = environment_sh(np.random.default_rng(0), LightConfig(), main=1.0, coloured=False)
        >>> e.shape == (3, NUM_SH), bool(np.allclose(e[0], e[2]))       # grey: the rows are equal
        (True, True)
    """
    env = np.zeros((3, NUM_SH))
    c0 = rng.uniform(*lc.ambient_range) * main / np.pi
    lo, hi = lc.environment_lobes_range
    k = int(rng.integers(lo, hi + 1))
    strengths = np.concatenate([[main], main * rng.uniform(*lc.secondary_range, k)])
    for b in strengths:
        col = _tint(rng, lc.tint) if coloured else np.ones(3)
        # lobe_sh(u) gives irradiance 2 pi / 3 at its centre: b / pi gives ~ 2 b / 3 there
        env[:, :9] += (b / np.pi) * col[:, None] * lobe_sh(_unit(rng, 1)[0])[None]
        c0 += 0.04 * b / np.pi  # keeps the truncated lobe's negative part covered
    env[:, 0] += c0 * UNIFORM_SH0
    return env


def _has_extras(cfg: SyntheticConfig) -> bool:
    c = cfg.camera
    return c.face_width_px_range is not None or c.textured_background_prob > 0 or cfg.occluders.enabled


def _frame_extras(cfg: SyntheticConfig, index: int, pose: np.ndarray, eye_px: np.ndarray) -> dict:
    """Full-frame framing (face width, eye centre anywhere that keeps the face in the frame), textured
    background and occluders of image ``index``, from its own stream (``scene_rng(seed, 2, index)``)."""
    rng = scene_rng(cfg.seed, 2, index)
    c, oc = cfg.camera, cfg.occluders
    out: dict = {}
    if c.face_width_px_range is not None:
        lo, hi = c.face_width_px_range
        w = float(np.exp(rng.uniform(math.log(lo), math.log(hi))))
        # the eye centre sits ~0.5 w from the face's sides, ~0.45 w below its top and ~0.75 w above its chin
        x0, x1 = 0.5 * w, c.width - 0.5 * w
        y0, y1 = 0.45 * w, c.height - 0.75 * w
        ex = rng.uniform(x0, x1) if x1 > x0 else c.width / 2
        ey = rng.uniform(y0, y1) if y1 > y0 else c.height / 2
        out["face_width_px"] = w
        eye_px[:] = (ex, ey)
    out["textured_background"] = bool(rng.random() < c.textured_background_prob)
    occ = []
    for name, p in (("hair", oc.hair_prob), ("hand", oc.hand_prob), ("microphone", oc.microphone_prob)):
        if rng.random() < p:
            occ.append(name)
    out["occluders"] = tuple(occ)
    out["occluder_seed"] = int(rng.integers(2 ** 31))
    return out
