"""Synthetic training faces: the Surrey Face Model rendered offscreen (pyrender, EGL) under known light.

What is rendered (all ranges in :class:`~facelight_torch.synth.config.SyntheticConfig`, see
``configs/synthetic.yaml``):

* geometry: random SFM identities (shape coefficients ~ N(0, sigma^2) on the rescaled basis), random blend of
  the 6 expression blendshapes, a head rotation (yaw/pitch/roll, about the SFM or the head frame's frontal) and
  a face placed like a Cropped Yale B image (eyes at a fixed pixel position and inter-ocular distance, small
  jitter) or, for full frames, of a given width anywhere in the frame (``camera.face_width_px_range``);
* background (:mod:`facelight_torch.synth.background`, smooth or textured) and occluders in front of the face
  (:mod:`facelight_torch.synth.occluders`: hair, hand, microphone; removed from the ``mask``);
* reflectance (:mod:`facelight_torch.synth.skin`): skin tone, smooth variation, darker brows and lips, eyes, optional
  freckles, stubble and make-up; GGX specular with a per-identity roughness and an oiliness map; subsurface
  scattering approximated by blurring the irradiance over the surface (red more than green more than blue);
* light (:mod:`facelight_torch.synth.scene`): Yale B directions, random directions, two or three lights, a
  degree-2 SH environment; cast shadows by ray casting (:mod:`facelight_torch.synth.shadows`), environment light
  attenuated by per-vertex ambient occlusion;
* camera (:mod:`facelight_torch.synth.sensor`): automatic exposure with jitter, gamma response, white balance
  (colour mode), shot + read noise, optional JPEG; 192 x 168 (H x W) by default, grey (like Yale B, stored as 3
  equal channels) or colour.

Shading is computed per vertex of a once-subdivided SFM mesh in numpy (:mod:`facelight_torch.synth.shading`:
Lambert + GGX + SH environment, shadow rays per vertex) and pyrender only rasterises the resulting vertex colours
(:mod:`facelight_torch.synth.rasterizer`, ``RenderFlags.FLAT``, which writes the colours unchanged: no gamma, 4x
MSAA). This is faster than pyrender's shadow-mapped PBR path and exact for the ground truth: without specular,
blur and occlusion a pixel is ``albedo / pi * E(n)``. The per-image arrays are those of the shard format
(:mod:`facelight_torch.synth.shards`).

Measured (2 shared CPU cores, Mesa llvmpipe, ``python -m facelight_torch.synth.render_profile``): ~45 ms CPU per
face in a worker process (rasterise 13, FaceMesh 7 with its thread, shadow rays 6, shading 5, identity albedo + AO
5 amortised, camera model 3). Projected vs detected landmarks: median ~4 px, 95th
~11 px (inner points ~3.5 / 10 px, face-oval points ~7 / 19 px) on 192 x 168 renders with a moderate light.

Example:
    >>> with FaceRenderer(SyntheticConfig()) as r:
    ...     out = r.render(0)           # dict of per-image arrays
    >>> out["image"].shape           # uint8 BGR
    (192, 168, 3)
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from facelight_torch.config import ConfigError
from facelight_torch.camera import Camera, rotation_from_euler
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.correspondence import NUM_LANDMARKS, default_path, load_correspondence
from facelight_torch.synth.mesh import MeshTopology
from facelight_torch.synth.rasterizer import Rasterizer
from facelight_torch.synth.scene import MAX_LIGHTS, Scene, sample_scene, scene_rng
from facelight_torch.synth.sensor import apply_response, finish_image
from facelight_torch.synth.shading import SH_DEGREE, sh_basis_np, shade_vertices
from facelight_torch.synth.shadows import ambient_occlusion, ray_visibility
from facelight_torch.synth.skin import IBUG_TO_SFM, LUMA, face_regions, luminance, sample_albedo

__all__ = ["FaceRenderer"]

#: this process's threadpoolctl controller and ``len(sys.modules)`` when it was made (see :func:`_single_thread_pools`)
_POOLS: dict[str, Any] = {}


def _single_thread_pools() -> Any:
    """A context that runs every loaded BLAS and OpenMP pool with one thread and restores them afterwards:
    ``threadpool_limits(limits=1)``, but the scan of the loaded libraries (about 1.3 ms CPU, 2 % of a face) is
    kept and redone only when modules were imported since, the way a new pool library gets loaded."""
    from threadpoolctl import ThreadpoolController

    if _POOLS.get("modules") != len(sys.modules):
        _POOLS["controller"] = ThreadpoolController()
        _POOLS["modules"] = len(sys.modules)
    return _POOLS["controller"].limit(limits=1)


# SFM vertices of the eye corners (iBUG 37, 40, 43, 46): the eye centres anchor the Yale-like framing.
_EYE_VERTS = ((IBUG_TO_SFM[37], IBUG_TO_SFM[40]), (IBUG_TO_SFM[43], IBUG_TO_SFM[46]))


@dataclass
class _Identity:
    coeffs: np.ndarray
    albedo: Any  # skin.Albedo
    ao: np.ndarray | None  # (Vs,)


class FaceRenderer:
    """Renders synthetic faces of a :class:`SyntheticConfig` image by image (one EGL context per instance).

    Args:
        cfg: the dataset config.
        model_dir: SFM folder (default ``shared_dir()/facemodels/sfm``).
        correspondence: SFM <-> FaceMesh correspondence for projected landmarks; ``"auto"`` loads the bundled
            ``facelight_torch/data/sfm_facemesh.npz`` (NaN projected landmarks if it is missing), None = none.

    Example:
        >>> with FaceRenderer(SyntheticConfig()) as r:
        ...     out = r.render(0)           # dict of per-image arrays, see the module docstring
        >>> out["image"].shape           # uint8 BGR
        (192, 168, 3)
    """

    def __init__(self, cfg: SyntheticConfig, model_dir: str | os.PathLike | None = None,
                 correspondence: Any = "auto") -> None:
        from facelight_torch.synth.facemodel import FaceModel

        self.cfg = cfg
        self.fm = FaceModel.load(model_dir)
        if self.cfg.face.num_shape_coeffs > self.fm.num_shape_components:
            raise ConfigError(f"face.num_shape_coeffs: {cfg.face.num_shape_coeffs} > the model's "
                              f"{self.fm.num_shape_components} components")
        self.topo = MeshTopology(self.fm.triangles, self.fm.num_vertices, cfg.render.subdivide)
        self.mean_sub = self.topo.subdivide_vertices(self.fm.mean)
        self.regions = face_regions(self.mean_sub)
        c = cfg.camera
        self.camera = Camera.for_frame(c.width, c.height, c.focal_px)
        self.raster = Rasterizer(c.width, c.height)
        # a first draw compiles llvmpipe's shaders for this state (about 50 ms CPU): part of the set-up, not of image
        # 0 (every draw clears the framebuffer, so it changes no picture)
        z = -10.0 * self.camera.focal
        self.raster.render(self.camera, np.array([[-1.0, -1.0, z], [1.0, -1.0, z], [0.0, 1.0, z]]),
                           np.array([[0, 1, 2]]), np.ones((3, 3)))
        if cfg.render.shadows or cfg.render.ambient_occlusion:
            from facelight_torch.synth import embree

            embree.warm_up()  # the ray caster's library and compiled loop are part of the set-up, not of image 0
        self.landmarker = None
        if cfg.detect_landmarks:
            from facelight_torch.face.landmarks import FaceLandmarker

            self.landmarker = FaceLandmarker(static_image_mode=True)
        if isinstance(correspondence, str) and correspondence == "auto":
            correspondence = load_correspondence() if default_path().is_file() else None
        self.correspondence = correspondence
        self._cache: dict[int, _Identity] = {}

    def close(self) -> None:
        """Release the GL context and MediaPipe."""
        self.raster.close()
        if self.landmarker is not None:
            self.landmarker.close()

    def __enter__(self) -> "FaceRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- randomness ------------------------------------------------------------------------------------------
    def identity(self, j: int) -> _Identity:
        """Shape coefficients, albedo and ambient occlusion of identity ``j`` (cached, deterministic)."""
        if j in self._cache:
            return self._cache[j]
        rng = scene_rng(self.cfg.seed, 0, j)
        f = self.cfg.face
        coeffs = np.zeros(self.fm.num_shape_components, np.float32)
        coeffs[: f.num_shape_coeffs] = rng.standard_normal(f.num_shape_coeffs) * f.shape_sigma
        alb = sample_albedo(rng, self.mean_sub, self.regions, self.cfg.skin)
        ao = None
        if self.cfg.render.ambient_occlusion:
            base = self.fm.shape(coeffs).astype(np.float64)
            ao_base = ambient_occlusion(base, self.fm.triangles, self.topo.base_normals(base),
                                        self.cfg.render.ao_directions)
            ao = np.asarray(self.topo.S @ ao_base)
        ident = _Identity(coeffs, alb, ao)
        self._cache = {j: ident}  # identities come in runs: keep only the last
        return ident

    def sample_scene(self, index: int) -> Scene:
        """Draw the random choices of image ``index`` (:func:`facelight_torch.synth.scene.sample_scene`)."""
        return sample_scene(self.cfg, index, len(self.fm.blendshape_names))

    # -- geometry --------------------------------------------------------------------------------------------
    def place(self, base: np.ndarray, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """Head vertices (V, 3) -> camera frame (V, 3) and the rotation (3, 3): the Yale-like framing, or the
        full-frame one (``scene.face_width_px``)."""
        R = rotation_from_euler(*scene.pose)
        if self.cfg.face.pose_frame == "head":
            from facelight_torch.face.head_frame import sfm_pose

            R = sfm_pose(R)  # the mesh's (SFM-frame) rotation of a head-frame pose
        eyes = [base[list(e)].mean(axis=0) for e in _EYE_VERTS]
        centre = (eyes[0] + eyes[1]) / 2
        c = self.cfg.camera
        if scene.face_width_px > 0:  # full frames: the face mask's width (ear to ear, ~150 mm) in px
            dist = self.camera.focal * float(np.ptp(base[:, 0])) / scene.face_width_px
        elif c.distance_mm is not None:
            dist = c.distance_mm
        else:
            dist = self.camera.focal * float(np.linalg.norm(eyes[1] - eyes[0])) / (c.interocular_px * scene.scale)
        ray = self.camera.ray(scene.eye_px)
        anchor = ray * (dist / -ray[2])
        return (base - centre) @ R.T + anchor, R

    def _blur(self, strength: float) -> Callable[[np.ndarray], np.ndarray]:
        W = self.topo.smooth
        steps = (4 * self.cfg.render.subdivide + 2, 2 * self.cfg.render.subdivide + 1, self.cfg.render.subdivide)
        mix = np.array([1.0, 0.7, 0.4]) * strength

        def blur(E: np.ndarray) -> np.ndarray:
            out = E.copy()
            for ch in range(3):
                b = E[:, ch]
                for _ in range(steps[ch]):
                    b = W @ b
                out[:, ch] = (1 - mix[ch]) * E[:, ch] + mix[ch] * b
            return out

        return blur

    def _occluders(self, scene: Scene, verts: np.ndarray, dirs: np.ndarray, rgb: np.ndarray,
                   gain: float) -> tuple[np.ndarray, np.ndarray]:
        """The occluder layer (:mod:`facelight_torch.synth.occluders`) placed from the posed face, lit by the
        scene's light (unshadowed) with the image's exposure and white balance."""
        from facelight_torch.synth.occluders import FaceBox, draw_occluders
        from facelight_torch.synth.shading import irradiance_sh

        uv = self.camera.project(verts)
        eyes = self.camera.project(np.stack([verts[list(e)].mean(axis=0) for e in _EYE_VERTS]))
        mouth = self.camera.project(verts[[IBUG_TO_SFM[49], IBUG_TO_SFM[55]]]).mean(axis=0)
        chin = self.camera.project(verts[IBUG_TO_SFM[9]][None])[0]
        box = FaceBox(float(uv[:, 0].min()), float(uv[:, 0].max()), float(uv[:, 1].min()), float(chin[1]),
                      float(eyes[:, 1].mean()), (float(mouth[0]), float(mouth[1])))
        wb = scene.white_balance

        def light_at(n: np.ndarray) -> np.ndarray:
            E = np.clip(dirs @ n, 0, None) @ rgb if len(dirs) else np.zeros(3)
            E = E + np.clip(irradiance_sh(scene.env_sh[:, :9], n[None])[0], 0, None)
            return E / np.pi * gain * wb

        c = self.cfg.camera
        return draw_occluders(c.height, c.width, scene.occluders, scene.occluder_seed, box, light_at, scene.gamma,
                              grey=not c.colour)

    # -- rendering -------------------------------------------------------------------------------------------
    def render(self, index_or_scene: int | Scene) -> dict[str, Any]:
        """Render one image; returns the per-image arrays of the shard format (singular names, no batch axis):
        ``image, sh, env_sh, landmarks, landmarks_proj, mask, identity, albedo, rotation, light_dirs,
        light_intensity, light_rgb, exposure, gamma, expression, pose, index``.

        The BLAS and OpenMP pools run one thread while it renders (threadpoolctl, :func:`_single_thread_pools`;
        restored afterwards): a
        multi-threaded OpenBLAS splits a product's sums differently, which moved ``landmarks_proj`` by a float32
        step between a Ray worker (``OMP_NUM_THREADS=1``) and a pool worker (two threads), so the bytes would
        depend on the engine and the machine's core count (``tests/test_render_threads.py``)."""
        with _single_thread_pools():
            return self._render(index_or_scene)

    def _render(self, index_or_scene: int | Scene) -> dict[str, Any]:
        scene = index_or_scene if isinstance(index_or_scene, Scene) else self.sample_scene(index_or_scene)
        cfg = self.cfg
        rc, cc = cfg.render, cfg.camera
        ident = self.identity(scene.identity)
        base = self.fm.shape(ident.coeffs, scene.expression.astype(np.float32)).astype(np.float64)
        verts, R = self.place(base, scene)
        P = self.topo.subdivide_vertices(verts)
        N = self.topo.normals(verts)
        dirs, rgb = scene.light_dirs, scene.light_rgb
        if rc.shadows and len(dirs):
            vis = ray_visibility(verts, self.fm.triangles, P, N, dirs)
        else:
            vis = None
        alb = ident.albedo
        view = -P / np.linalg.norm(P, axis=1, keepdims=True)  # toward the camera (the mesh lies at z < 0)
        lin = shade_vertices(
            P, N, alb.albedo, dirs, rgb, visibility=vis, env_sh=scene.env_sh[:, :9],
            ao=ident.ao, specular=alb.specular if rc.specular else None, roughness=alb.roughness,
            blur=self._blur(alb.subsurface) if rc.subsurface and alb.subsurface > 0 else None, view=view,
        )
        # automatic exposure on the visible face, bounded by the gain the main light alone would need
        front = (np.einsum("ij,ij->i", N, view) > 0.3) & (self.regions.face > 0.5)
        if not front.any():
            front = np.ones(len(P), bool)
        lum = lin @ LUMA.astype(np.float64)
        p95 = float(np.percentile(lum[front], 95))
        main = float(rgb[0] @ LUMA) if len(rgb) else 1.0
        ref = float(np.percentile(luminance(alb.albedo)[front], 95)) * main / np.pi
        gain = min(scene.exposure_target / max(p95, 1e-9), cc.max_gain * scene.exposure_target / max(ref, 1e-9))
        gain *= math.exp(scene.exposure_jitter)
        cam_lin = lin * gain * scene.white_balance[None]
        if cc.colour:
            vcol = apply_response(cam_lin, scene.gamma)
        else:
            vcol = np.repeat(apply_response(cam_lin @ LUMA.astype(np.float64), scene.gamma)[:, None], 3, axis=1)
        rgb_img, alpha = self.raster.render(self.camera, P, self.topo.faces, vcol)
        overlay = self._occluders(scene, verts, dirs, rgb, gain) if scene.occluders else None
        img = finish_image(rgb_img, alpha, scene, cc, overlay)
        # ground truth
        k = len(dirs)
        sh = scene.env_sh.copy()
        if k:
            sh += rgb.T @ sh_basis_np(dirs, SH_DEGREE)
        sh = sh * (gain * scene.white_balance)[:, None]
        env = scene.env_sh * (gain * scene.white_balance)[:, None]
        light_dirs = np.zeros((MAX_LIGHTS, 3), np.float32)
        light_dirs[:k] = dirs
        light_rgb = np.zeros((MAX_LIGHTS, 3), np.float32)
        light_rgb[:k] = rgb * gain * scene.white_balance[None]
        light_int = np.zeros(MAX_LIGHTS, np.float32)
        light_int[:k] = light_rgb[:k] @ LUMA
        lm = np.full((NUM_LANDMARKS, 2), np.nan, np.float32)
        if self.landmarker is not None:
            det = self.landmarker.detect(img)
            if det is not None:
                lm = det[:, :2].astype(np.float32)
        lmp = np.full((NUM_LANDMARKS, 2), np.nan, np.float32)
        if self.correspondence is not None:
            lmp = self.camera.project(self.correspondence.points(verts, self.fm.triangles)).astype(np.float32)
        return {
            "image": img,
            "sh": sh.astype(np.float32),
            "env_sh": env.astype(np.float32),
            "landmarks": lm,
            "landmarks_proj": lmp,
            "mask": ((alpha >= 0.5) & (overlay is None or overlay[1] < 0.5)).astype(np.uint8),
            "identity": np.int32(scene.identity),
            "albedo": np.float32(alb.mean),
            "rotation": R.astype(np.float32),
            "light_dirs": light_dirs,
            "light_intensity": light_int,
            "light_rgb": light_rgb,
            "exposure": np.float32(gain),
            "gamma": np.float32(scene.gamma),
            "expression": scene.expression.astype(np.float32),
            "pose": scene.pose.astype(np.float32),
            "index": np.int64(scene.index),
        }
