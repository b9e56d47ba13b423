"""Typed training configuration (``facelight train --config configs/NAME.yaml``).

Example (``configs/yale.yaml``)::

    name: yale
    data: {source: yale}
    positions: {frame: landmarks, spacing: 0.05, num_points: 300, footprint: 0.03}
    fit: {degree: 4, ridge: 0.001}
    estimator: {solver: single}
    cv: {folds: 4}

Synthetic-only (``configs/synthetic-only.yaml``): ``data: {source: synthetic, synthetic_dir: runs/synthetic-train,
render_config: configs/synthetic-train.yaml}`` fits on renders only (rendered first when the folder is missing or
unfinished). Relative paths are relative to the working directory (the repository root).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from facelight_torch.errors import ConfigError
from facelight_torch.face.positions import DEFAULT_NUM_POINTS
from facelight_torch.face.sampling import DEFAULT_FOOTPRINT
from facelight_torch.light.estimator import EstimatorSettings
from facelight_torch.light.sh_numpy import MAX_RTF_DEGREE

__all__ = ["TrainConfig", "DataConfig", "PositionsConfig", "FitConfig", "CVConfig", "RefineConfig", "PullConfig"]


@dataclass
class DataConfig:
    # "mixed": the renders of synthetic_dir plus the Yale B photographs (yale_dir, subjects, landmarks); with
    # head_pose "known" the renders' lights go into the head frame by their known pose and Yale B's by the
    # tracked subject poses; cross-validation folds are then over the Yale B subjects (renders always train)
    source: Literal["yale", "synthetic", "mixed"] = "yale"
    yale_dir: Optional[Path] = None  # default: $FACELIGHT_SHARED/data/CroppedYale
    subjects: Optional[list[str]] = None  # default: all
    synthetic_dir: Optional[Path] = None  # a render-faces output folder
    landmarks: Literal["subject", "image"] = "subject"
    # renders: FaceMesh run on the image ("detected", the registration used on real images), the mesh points
    # projected ("projected", exact), or projected plus FaceMesh's mean offset from them ("debiased")
    synthetic_landmarks: Literal["detected", "projected", "debiased"] = "projected"
    render_config: Optional[Path] = None  # render-faces config: render synthetic_dir first if missing/unfinished
    render_workers: int = 2
    linearise: bool = True  # renders: undo each image's gamma (False only to measure what it is worth)
    saturation: float = 0.985  # renders: linear samples at or above are clipped data (missing), as at run time
    # Yale B: the light of each image put into the head frame with the subject's tracked pose relative to the
    # mean pose of all subjects ("tracked", train/head_pose.py), or taken as it is ("none": all heads frontal)
    # renders: "known" puts each render's light into the head frame with its known pose (the shard's SFM-frame
    # rotation through face/head_frame.head_pose, what the tracker reads on it); "none" keeps the camera frame
    head_pose: Literal["none", "tracked", "known"] = "none"
    # renders with head_pose "known": the frame the lights are put in: "head" (the one head frame,
    # face/head_frame.head_from_sfm: what the tracker reads on the render) or "sfm" (the mesh's own frame taken as
    # the head frame: an ablation, real faces are not tracked in it; see README)
    render_pose_frame: Literal["head", "sfm"] = "head"
    # renders: drop the sample positions whose footprint leaves the visible-face mask (background, occluders)
    use_mask: bool = False
    # mixed: every Yale B image enters the fit this many times (its weight against the renders)
    yale_weight: int = 1
    # renders: tracker-like landmark noise, std in eye distances (per image one shift + per landmark)
    synthetic_landmark_noise: float = 0.0

    def validate(self) -> None:
        if self.source in ("synthetic", "mixed") and self.synthetic_dir is None:
            raise ConfigError(f"data.synthetic_dir is required for data.source {self.source!r}")
        if self.render_workers < 1:
            raise ConfigError(f"data.render_workers must be >= 1, got {self.render_workers}")
        if self.head_pose == "tracked" and self.source != "yale":
            raise ConfigError("data.head_pose 'tracked' is for Yale B; renders use 'known' (their own pose)")
        if self.head_pose == "known" and self.source == "yale":
            raise ConfigError("data.head_pose 'known' is for renders (data.source synthetic or mixed); Yale B uses "
                              "'tracked'")
        if not 1 <= self.yale_weight <= 100:
            raise ConfigError(f"data.yale_weight must be in 1..100, got {self.yale_weight}")
        if not 0 <= self.synthetic_landmark_noise <= 0.2:
            raise ConfigError(f"data.synthetic_landmark_noise must be in [0, 0.2], got {self.synthetic_landmark_noise}")
        if not 0 < self.saturation <= 1:
            raise ConfigError(f"data.saturation must be in (0, 1], got {self.saturation}")


@dataclass
class PositionsConfig:
    frame: Literal["landmarks", "eyes"] = "landmarks"
    spacing: float = 0.05  # dense grid step, eye distances
    num_points: int = DEFAULT_NUM_POINTS  # J kept by reliability
    footprint: float = DEFAULT_FOOTPRINT  # sampling radius, eye distances
    outline: bool = False  # candidates also in the face outline's triangles (cheek and jaw edges)

    def validate(self) -> None:
        if not 0.005 <= self.spacing <= 0.5:
            raise ConfigError(f"positions.spacing must be in [0.005, 0.5], got {self.spacing}")
        if self.num_points < 16:
            raise ConfigError(f"positions.num_points must be >= 16, got {self.num_points}")
        if not 0 <= self.footprint <= 0.2:
            raise ConfigError(f"positions.footprint must be in [0, 0.2], got {self.footprint}")


@dataclass
class FitConfig:
    degree: int = 4
    ridge: float = 1e-3
    black_level: float = 0.035
    weight_positions: bool = False  # inverse-variance weights per position (measured: worse on Yale B)
    # report the mean true direction of the training images whose estimate is nearly all ambient for such
    # estimates (train.fit.directionless_direction, light.core.with_directionless_prior; Yale B CV: reports/bench/
    # hard_cases.md); False = the fitted light's own direction
    directionless_prior: bool = True
    # camera gamma stored in the model and applied to images at run time (1 = linear camera, e.g. Yale B);
    # Yale training images are linearised with it too, renders with their own per-image gamma
    runtime_gamma: float = 1.0

    def validate(self) -> None:
        if not 0.5 <= self.runtime_gamma <= 4.0:
            raise ConfigError(f"fit.runtime_gamma must be in [0.5, 4], got {self.runtime_gamma}")
        if not 1 <= self.degree <= MAX_RTF_DEGREE:  # what the exported estimator evaluates
            raise ConfigError(f"fit.degree must be 1..{MAX_RTF_DEGREE}, got {self.degree}")
        if self.ridge < 0:
            raise ConfigError(f"fit.ridge must be >= 0, got {self.ridge}")


@dataclass
class CVConfig:
    folds: int = 0  # subject-disjoint folds; 0 = no cross-validation

    def validate(self) -> None:
        if self.folds < 0 or self.folds == 1:
            raise ConfigError(f"cv.folds must be 0 or >= 2, got {self.folds}")


@dataclass
class RefineConfig:
    """End-to-end refinement of the RTF layer after the closed-form fit (``train/refine.py``)."""

    enabled: bool = False
    steps: int = 200
    lr: float = 1e-3
    anchor: float = 1.0  # weight of ||T - T0||^2 / ||T0||^2 (relative: scale-free)
    unlabeled_weight: float = 0.0  # photometric term on images whose labels are not used
    photometric_weight: float = 1.0  # photometric term on labelled images
    light_weight: float = 1.0  # 1 - cos(estimated direction, true direction) on labelled images
    temperature: float = 0.05  # soft-argmin over directions: within ~(1 + t) of the best residual
    batch_size: int = 128
    unlabeled_subjects: Optional[list[str]] = None  # these persons' labels are withheld (photometric only)
    # the samples the refinement sees: those of data.landmarks ("data") or every image's own landmarks ("image",
    # Yale B: the landmark jitter between lights that a tracker gives at run time)
    landmarks: Literal["data", "image"] = "data"
    # the refinement holds its faces in memory: at most this many, a uniform seeded sample of the training faces
    # (steps x batch_size = 25600 draws by default, so a larger sample would mostly go unseen; ~20 kB per face)
    max_faces: int = 10000

    def validate(self) -> None:
        if self.steps < 0:
            raise ConfigError(f"refine.steps must be >= 0, got {self.steps}")
        if not self.lr > 0:
            raise ConfigError(f"refine.lr must be > 0, got {self.lr}")
        for name in ("anchor", "unlabeled_weight", "photometric_weight", "light_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"refine.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.temperature <= 10:
            raise ConfigError(f"refine.temperature must be in (0, 10], got {self.temperature}")
        if self.batch_size < 1:
            raise ConfigError(f"refine.batch_size must be >= 1, got {self.batch_size}")
        if self.max_faces < 1:
            raise ConfigError(f"refine.max_faces must be >= 1, got {self.max_faces}")


@dataclass
class PullConfig:
    """The light's pull on per-image landmarks (``face/landmark_pull.py``), fitted on the training subjects and
    stored in the model (Yale B data only: it needs each image's own and its subject's median landmarks; other
    sources fit none). CV: fitted inside each fold."""

    enabled: bool = True
    degree: int = 2  # SH bands of the head-frame light direction (1 or 2)
    ridge: float = 0.01  # relative to the normal matrix's mean diagonal (CV: 0.001 -> 6.999, 0.01 -> 6.992 deg)
    min_images: int = 3  # training lights seen in fewer faces (with landmarks) are left out

    def validate(self) -> None:
        from facelight_torch.face.landmark_pull import PULL_DEGREES

        if self.degree not in PULL_DEGREES:
            raise ConfigError(f"landmark_pull.degree must be one of {PULL_DEGREES}, got {self.degree}")
        if not self.ridge >= 0:
            raise ConfigError(f"landmark_pull.ridge must be >= 0, got {self.ridge}")
        if self.min_images < 1:
            raise ConfigError(f"landmark_pull.min_images must be >= 1, got {self.min_images}")


@dataclass
class TrainConfig:
    name: str = "model"
    data: DataConfig = field(default_factory=DataConfig)
    positions: PositionsConfig = field(default_factory=PositionsConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    cv: CVConfig = field(default_factory=CVConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    landmark_pull: PullConfig = field(default_factory=PullConfig)
    seed: int = 0
