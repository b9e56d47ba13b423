"""Configuration of a synthetic face data set: counts, seed, camera, face, skin, light and renderer sections.

The YAML form is ``configs/synthetic.yaml`` (read with :func:`facelight_torch.config.load_config`; an unknown key
is an error). Every section has a ``validate()`` that raises ValueError naming the field.

Example:
    >>> cfg = SyntheticConfig(num_images=16, shard_size=4)
    >>> cfg.validate(); cfg.camera.height, cfg.camera.width
    (192, 168)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from facelight_torch.errors import ConfigError
from facelight_torch.synth.skin import SkinConfig

__all__ = ["CameraConfig", "FaceConfig", "LightConfig", "OccluderConfig", "RenderConfig", "SyntheticConfig"]


def _check_range(name: str, r: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    a, b = r
    if not (lo <= a <= b <= hi):
        raise ValueError(f"{name}: need {lo} <= low <= high <= {hi}, got {[a, b]}")


@dataclass
class CameraConfig:
    """Image size, framing and the camera's response.

    The head is placed so that its eye centres project to ``eye_center_px`` with ``interocular_px`` between them
    (the Cropped Yale B framing: eyes at about (84.7, 49.5) px, 97 px apart, measured with FaceMesh), unless
    ``distance_mm`` fixes the distance instead.
    """

    height: int = 192
    width: int = 168
    focal_px: float = 1500.0
    distance_mm: float | None = None
    interocular_px: float = 97.0
    eye_center_px: tuple[float, float] = (84.7, 49.5)
    shift_jitter_px: float = 2.0
    scale_jitter: float = 0.04
    colour: bool = False
    gamma_range: tuple[float, float] = (1.8, 2.4)
    exposure_target_range: tuple[float, float] = (0.4, 0.9)  # 95th percentile of the lit face, linear
    exposure_jitter: float = 0.25  # std of log gain after auto exposure
    max_gain: float = 5.0  # relative to the gain under the main light from the front
    white_balance_jitter: float = 0.04  # colour mode only
    shot_noise_range: tuple[float, float] = (0.0, 0.004)  # variance per unit linear signal
    read_noise_range: tuple[float, float] = (0.001, 0.008)  # std, linear
    jpeg_prob: float = 0.3
    jpeg_quality_range: tuple[int, int] = (60, 95)
    background_range: tuple[float, float] = (0.0, 0.35)  # linear background level
    # full frames: the face's width (px, log-uniform) and its centre anywhere in the frame that keeps the face
    # inside; None = the Yale-like framing above (interocular_px, eye_center_px)
    face_width_px_range: tuple[float, float] | None = None
    textured_background_prob: float = 0.0  # a textured background (room-like) instead of the smooth one

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if self.face_width_px_range is not None:
            _check_range("camera.face_width_px_range", self.face_width_px_range, 16.0, float(min(self.width, self.height)))
        if not 0 <= self.textured_background_prob <= 1:
            raise ConfigError(f"camera.textured_background_prob must be in [0, 1], got {self.textured_background_prob}")
        if not (16 <= self.height <= 4096 and 16 <= self.width <= 4096):
            raise ConfigError(f"camera.height/width must be in 16..4096, got {self.height}x{self.width}")
        if self.focal_px <= 0:
            raise ConfigError(f"camera.focal_px must be > 0, got {self.focal_px}")
        if self.distance_mm is not None and self.distance_mm <= 200:
            raise ConfigError(f"camera.distance_mm must be > 200 (the face model is ~200 mm deep), got {self.distance_mm}")
        if self.interocular_px <= 0:
            raise ConfigError(f"camera.interocular_px must be > 0, got {self.interocular_px}")
        _check_range("camera.gamma_range", self.gamma_range, 0.5, 4.0)
        _check_range("camera.exposure_target_range", self.exposure_target_range, 0.01, 4.0)
        _check_range("camera.shot_noise_range", self.shot_noise_range, 0.0)
        _check_range("camera.read_noise_range", self.read_noise_range, 0.0)
        _check_range("camera.jpeg_quality_range", self.jpeg_quality_range, 1, 100)
        _check_range("camera.background_range", self.background_range, 0.0, 1.0)
        if not 0 <= self.jpeg_prob <= 1:
            raise ConfigError(f"camera.jpeg_prob must be in [0, 1], got {self.jpeg_prob}")
        if self.max_gain <= 0 or self.exposure_jitter < 0 or self.scale_jitter < 0 or self.shift_jitter_px < 0:
            raise ConfigError("camera.max_gain must be > 0 and the jitters >= 0")


@dataclass
class FaceConfig:
    """Identity, expression and head pose (angles in degrees, uniform in [-max, max])."""

    shape_sigma: float = 1.0
    num_shape_coeffs: int = 63
    expression_prob: float = 0.6
    expression_max: float = 1.0
    yaw_deg: float = 8.0
    pitch_deg: float = 6.0
    roll_deg: float = 4.0
    # the frame the pose is drawn in: "sfm" (about the SFM mesh's own frontal) or "head" (about the head frame's
    # frontal, face/head_frame.py: what the tracker calls frontal on a real face; the SFM mesh is then pitched
    # by FRONTAL_PITCH_DEG on top of the drawn pose)
    pose_frame: Literal["sfm", "head"] = "sfm"

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if self.shape_sigma < 0 or not 0 <= self.num_shape_coeffs <= 63:
            raise ConfigError("face.shape_sigma must be >= 0 and face.num_shape_coeffs in 0..63")
        if not 0 <= self.expression_prob <= 1 or self.expression_max < 0:
            raise ConfigError("face.expression_prob must be in [0, 1] and face.expression_max >= 0")
        for n in ("yaw_deg", "pitch_deg", "roll_deg"):
            if not 0 <= getattr(self, n) <= 60:
                raise ConfigError(f"face.{n} must be in [0, 60], got {getattr(self, n)}")


@dataclass
class LightConfig:
    """Light set-ups: probabilities of the three modes (normalised), intensities and the environment.

    Intensities are in scene units where a white Lambertian surface facing a light of intensity 1 is 1 / pi.
    """

    yale_prob: float = 0.4
    sphere_prob: float = 0.3
    multi_prob: float = 0.3
    intensity_range: tuple[float, float] = (0.6, 1.0)
    secondary_range: tuple[float, float] = (0.2, 1.0)  # relative to the main light
    env_prob: float = 0.9
    ambient_range: tuple[float, float] = (0.02, 0.35)  # uniform part, irradiance relative to the main light
    env_lobes_max: int = 2
    lobe_range: tuple[float, float] = (0.0, 0.3)  # broad lobes, relative to the main light
    coloured: bool = False  # tinted lights and environment (colour mode only)
    tint: float = 0.15
    # a fourth mode: environment light only (no delta light): a bright broad lobe (a window, the sky) plus
    # weaker lobes and the ambient part, degree-2 SH, occluded by the face's ambient occlusion
    environment_prob: float = 0.0
    environment_lobes_range: tuple[int, int] = (1, 4)  # lobes besides the main one

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        ps = (self.yale_prob, self.sphere_prob, self.multi_prob, self.environment_prob)
        if min(ps) < 0 or sum(ps) <= 0:
            raise ConfigError(f"light: yale_prob, sphere_prob, multi_prob, environment_prob must be >= 0 with a "
                              f"positive sum, got {ps}")
        _check_range("light.environment_lobes_range", self.environment_lobes_range, 0, 8)
        _check_range("light.intensity_range", self.intensity_range, 1e-6)
        _check_range("light.secondary_range", self.secondary_range, 0.0)
        _check_range("light.ambient_range", self.ambient_range, 0.0)
        _check_range("light.lobe_range", self.lobe_range, 0.0)
        if not 0 <= self.env_prob <= 1:
            raise ConfigError(f"light.env_prob must be in [0, 1], got {self.env_prob}")
        if not 0 <= self.env_lobes_max <= 8:
            raise ConfigError(f"light.env_lobes_max must be in 0..8, got {self.env_lobes_max}")


@dataclass
class OccluderConfig:
    """Things in front of the face (drawn over face and background, lit by the scene's light): hair falling over
    the forehead and temples, a hand, a microphone. Probabilities per image; 0 = never (the default)."""

    hair_prob: float = 0.0
    hand_prob: float = 0.0
    microphone_prob: float = 0.0

    def validate(self) -> None:
        """Range checks; raises ConfigError naming the field."""
        for n in ("hair_prob", "hand_prob", "microphone_prob"):
            if not 0 <= getattr(self, n) <= 1:
                raise ConfigError(f"occluders.{n} must be in [0, 1], got {getattr(self, n)}")

    @property
    def enabled(self) -> bool:
        return max(self.hair_prob, self.hand_prob, self.microphone_prob) > 0


@dataclass
class RenderConfig:
    """Renderer quality switches."""

    subdivide: int = 1  # midpoint subdivisions of the SFM mesh for shading (0..2)
    shadows: bool = True
    specular: bool = True
    subsurface: bool = True
    ambient_occlusion: bool = True
    ao_directions: int = 32

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if not 0 <= self.subdivide <= 2:
            raise ConfigError(f"render.subdivide must be 0, 1 or 2, got {self.subdivide}")
        if not 4 <= self.ao_directions <= 256:
            raise ConfigError(f"render.ao_directions must be in 4..256, got {self.ao_directions}")


@dataclass
class SyntheticConfig:
    """The whole dataset: counts, seed and the sections above (YAML: ``configs/synthetic.yaml``)."""

    seed: int = 0
    num_images: int = 20000
    images_per_identity: int = 8
    shard_size: int = 256
    detect_landmarks: bool = True
    compress: bool = True
    camera: CameraConfig = field(default_factory=CameraConfig)
    face: FaceConfig = field(default_factory=FaceConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)
    light: LightConfig = field(default_factory=LightConfig)
    occluders: OccluderConfig = field(default_factory=OccluderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.num_images < 1 or self.images_per_identity < 1 or self.shard_size < 1:
            raise ConfigError("num_images, images_per_identity and shard_size must be >= 1")

