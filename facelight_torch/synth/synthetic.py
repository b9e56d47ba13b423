"""Synthetic training faces, one import: the public names of the ``facelight_torch.synth`` modules that render them.

The code lives in one module per concern (none of them imports this one); the camera model and the head
rotation are the project's one :mod:`facelight_torch.camera`:

===========================  ===================================================================================
``synth.config``             :class:`SyntheticConfig` and its camera / face / light / occluder / render sections
``synth.scene``              the random choices of one image (:class:`Scene`, :func:`sample_scene`, Yale B dirs)
``synth.mesh``               :class:`MeshTopology` (subdivision, normals, smoothing)
``synth.shading``            SH irradiance, Lambert + GGX + environment per vertex (:func:`shade_vertices`)
``synth.shadows``            shadow rays and ambient occlusion (embree through trimesh)
``synth.background``         smooth or textured backgrounds (:func:`background_linear`)
``synth.occluders``          hair, hand, microphone in front of the face (:func:`draw_occluders`)
``synth.sensor``             response curve, background, noise, JPEG (:func:`finish_image`)
``synth.rasterizer``         :class:`Rasterizer` (pyrender, EGL, vertex colours)
``synth.renderer``           :class:`FaceRenderer`: one image from a config and an index
``synth.shards``             the on-disk format: shard files, manifest, :func:`load_dataset`
``synth.worker``             :func:`render_shard` and the state of a worker process
``synth.driver``             :func:`render_dataset`: plan, resume, engines, progress
``synth.render_faces``       the ``facelight render-faces`` command line
===========================  ===================================================================================

Example:
    >>> from facelight_torch.synth import synthetic as syn
    >>> syn.SyntheticConfig().shard_size
    256
"""
from __future__ import annotations

from facelight_torch.camera import Camera, rotation_from_euler
from facelight_torch.synth.background import background_linear
from facelight_torch.synth.config import (
    CameraConfig,
    FaceConfig,
    LightConfig,
    OccluderConfig,
    RenderConfig,
    SyntheticConfig,
)
from facelight_torch.synth.driver import render_dataset
from facelight_torch.synth.mesh import MeshTopology
from facelight_torch.synth.rasterizer import Rasterizer
from facelight_torch.synth.render_faces import configure_parser, main
from facelight_torch.synth.renderer import FaceRenderer
from facelight_torch.synth.scene import MAX_LIGHTS, YALE_AZEL, Scene, environment_sh, lobe_sh, sample_scene
from facelight_torch.synth.occluders import OCCLUDERS, FaceBox, draw_occluders
from facelight_torch.synth.sensor import apply_response, finish_image, inverse_response
from facelight_torch.synth.shading import (
    NUM_SH,
    SH_DEGREE,
    clamped_cosine_np,
    ggx_specular,
    irradiance_sh,
    sh_basis_np,
    shade_vertices,
)
from facelight_torch.synth.shadows import ambient_occlusion, ray_visibility
from facelight_torch.synth.shards import FORMAT, REQUIRED_ARRAYS, SHARD_ARRAYS, VERSION, load_dataset, shard_name
from facelight_torch.synth.worker import render_shard

__all__ = [
    "CameraConfig", "FaceConfig", "LightConfig", "OccluderConfig", "RenderConfig", "SyntheticConfig",
    "background_linear", "OCCLUDERS", "FaceBox", "draw_occluders", "environment_sh", "YALE_AZEL", "MAX_LIGHTS",
    "Scene", "sample_scene", "lobe_sh", "FORMAT", "VERSION", "SHARD_ARRAYS", "REQUIRED_ARRAYS", "shard_name",
    "SH_DEGREE", "NUM_SH", "sh_basis_np", "irradiance_sh", "clamped_cosine_np", "ggx_specular", "shade_vertices",
    "ray_visibility", "ambient_occlusion", "apply_response", "inverse_response", "finish_image", "Rasterizer",
    "Camera", "rotation_from_euler", "MeshTopology", "FaceRenderer", "render_shard", "render_dataset",
    "load_dataset", "configure_parser", "main",
]
