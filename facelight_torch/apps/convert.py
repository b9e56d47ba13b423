"""``facelight convert DIR/lighting.jsonl --to arkit|webxr|threejs [--out FILE]``: the light in engines' layouts.

facelight's light (CONVENTIONS.md): real orthonormal SH **radiance** coefficients, degree 2, order
``k = l (l + 1) + m`` (Y00, Y1-1 ~ y, Y10 ~ z, Y11 ~ x, Y2-2 ~ xy, Y2-1 ~ yz, Y20 ~ 3z^2 - 1, Y21 ~ xz,
Y22 ~ x^2 - y^2), no Condon-Shortley phase, rows R, G, B, in the **camera frame** (x right, y up, z toward the
camera); directions point **toward** the light; shading of a surface is ``albedo * irradiance`` (no 1/pi).

Engine conventions (sources: three.js ``src/math/SphericalHarmonics3.js``; MDN / W3C WebXR Lighting Estimation;
Apple ARKit and SceneKit reference pages):

* **three.js** ``LightProbe.sh`` (``SphericalHarmonics3``): ``coefficients`` = 9 ``Vector3`` (RGB), radiance
  coefficients in exactly facelight's basis and order (``getAt`` evaluates ``0.282095``, ``0.488603 y``,
  ``0.488603 z``, ``0.488603 x``, ``1.092548 xy``, ``1.092548 yz``, ``0.315392 (3z^2 - 1)``, ``1.092548 xz``,
  ``0.546274 (x^2 - y^2)``); ``getIrradianceAt`` convolves with pi, 2pi/3, pi/4; the shaders then use
  ``irradiance * BRDF_Lambert = irradiance * albedo / pi``. World frame y up, right-handed, a camera with the
  identity pose looks down -z, so facelight's camera frame is three.js's frame of a camera at the origin with no
  rotation. Written as ``{"coefficients": [[r, g, b] x 9]}`` (``new SphericalHarmonics3().fromArray(flat)``
  takes the flattened list).
  **Materials** (checked in a real three.js in headless Chromium by ``tests/test_engine_threejs.py``: a white
  sphere lit only by this probe, float render target, linear output, no tone mapping, against facelight's
  ``albedo * irradiance``): in **r170** ``MeshStandardMaterial`` (white, roughness 1, metalness 0),
  ``MeshLambertMaterial`` and ``MeshPhysicalMaterial`` with ``specularIntensity: 0`` all match to 2e-4 relative
  per pixel. In **r187** (the releases between were not checked) ``MeshStandardMaterial`` takes the energy of
  its default 4 % specular layer out of the probe's diffuse: it is 1.5-7 % darker, by a factor that depends only
  on the viewing angle (darkest at grazing angles); ``MeshLambertMaterial`` and ``MeshPhysicalMaterial`` with
  ``specularIntensity: 0`` still match to 2e-4. Use one of those two for an exact diffuse match.
* **WebXR** ``XRLightEstimate.sphericalHarmonicsCoefficients``: ``Float32Array`` of 27 = 9 RGB triplets
  interleaved (``[r0, g0, b0, r1, ...]``), same order as three.js (three.js's ``XREstimatedLight`` copies it
  with ``sh.fromArray``), in the probe space (y up, right-handed). ``primaryLightDirection``: the direction **to**
  the light, ``{x, y, z, w: 0}``; ``primaryLightIntensity``: RGB in ``{x, y, z, w: 1}``.
  Checked (the same browser test) through three r170's own ``XREstimatedLight`` code fed a stand-in
  ``XRFrame.getLightEstimate``: the ``LightProbe`` it fills renders the same sphere within 2e-4, its
  ``DirectionalLight`` sits at ``primaryLightDirection`` with colour x intensity = ``primaryLightIntensity``.
  Not checkable here: a real device's estimate (its reference space and scale). Note that three's
  ``XREstimatedLight`` adds the directional light **on top of** the probe, which already holds it; for a
  facelight light that counts the dominant light twice (``facelight view`` subtracts it from the probe instead).
* **ARKit** ``ARDirectionalLightEstimate.sphericalHarmonicsCoefficients``: 27 32-bit floats in "separate red,
  green and blue data planes" (``[r0..r8, g0..g8, b0..b8]``), world space (y up, right-handed, -z forward of the
  camera at the session's origin). ``primaryLightDirection``: normalised, world space, "the orientation" of the
  light; ``primaryLightIntensity`` in lumens.
  **Assumptions** (Apple does not document them): the coefficient order within a plane is the standard
  ``l, m`` order above with the same basis as three.js; the coefficients are radiance for a renderer that
  shades with ``albedo / pi * irradiance`` (like SceneKit's physically based probe); ``primaryLightDirection``
  is the direction the light **travels** (from the light toward the scene, as a SceneKit light node's -z), i.e.
  minus facelight's direction; lumens = ``intensity * lumens_per_unit`` (default 1000, ARKit's "neutral"
  ambient intensity, since facelight's units are relative image units).
  **SceneKit**: ``SCNLight.sphericalHarmonicsCoefficients`` (type ``.probe``) has the same layout (27 floats,
  "three noninterleaved data sets", level 2) but is read-only (``ARSCNView`` fills it from ARKit), so the planes
  are for your own shading (a shader modifier or Metal evaluating three.js's basis above, ``albedo / pi`` times the
  irradiance). The primary light maps to a ``.directional`` ``SCNLight`` whose node's front (-z) is
  ``primaryLightDirection`` (``node.simdLook(at: node.simdWorldPosition + primaryLightDirection)``), intensity in
  lumens. **Tested**: the planes are exactly the three.js triplets de-interleaved and, read back that way, render
  the same sphere in three.js within 2e-4; the direction is minus facelight's; lumens = luminance-weighted RGB
  intensity x ``lumens_per_unit``. **Not testable here** (no Apple device, and Apple does not document it; a
  developer-forum thread, 130050, asks the same): the basis order and normalisation inside a plane, ARKit's frame
  of the coefficients and the sign convention of ``primaryLightDirection``.

Normalisation: engines shade with ``albedo / pi`` and facelight with ``albedo``, so all coefficients (and the
primary intensities) are multiplied by ``pi`` by default (``scale``), which makes a white diffuse object in the
engine as bright as in facelight's compositor. Axes: facelight's camera frame -> the engine's world frame is the
identity for a camera at the world origin without rotation; give ``rotation`` (camera -> world, 3 x 3) to rotate
the light (``rotate_sh``) and the direction into a posed camera's world.

Output: one JSON document ``{"format", "engine", "frames": [...]}`` with one entry per line of
``lighting.jsonl``: ``frame``, ``t``, and the engine's fields, or ``null`` fields for frames without a light.

Example:
    $ facelight convert runs/clip/lighting.jsonl --to webxr --out runs/clip/webxr.json
    >>> sh = np.zeros((3, 9)); sh[:, 3] = 0.488603          # a white light from +x (band 1, x term)
    >>> [round(v, 4) for v in convert_light(sh, np.array([1.0, 0, 0]), 1.0, "threejs")["coefficients"][3]]
    [1.535, 1.535, 1.535]
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np

from facelight_torch.errors import InputError
from facelight_torch.light.core import C1, LUMA

__all__ = ["ENGINES", "convert_light", "convert_file", "to_engine_frame", "configure_parser", "main"]

ENGINES = ("arkit", "webxr", "threejs")


def to_engine_frame(sh: np.ndarray, direction: np.ndarray, rotation: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame light (3, 9) and direction (3,) -> the engine's world frame (identity without ``rotation``)."""
    s = np.asarray(sh, np.float64)
    d = np.asarray(direction, np.float64)
    if rotation is None:
        return s, d
    import torch

    from facelight_torch.light.sh import rotate_sh

    R = np.asarray(rotation, np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"rotation must be a proper 3x3 rotation (camera -> world), got {R.tolist()}")
    return rotate_sh(torch.from_numpy(s), torch.from_numpy(R)).numpy(), R @ d


def convert_light(sh: np.ndarray, direction: np.ndarray, intensity: float, engine: str, scale: float = math.pi,
                  rotation: np.ndarray | None = None, lumens_per_unit: float = 1000.0) -> dict:
    """One light in an engine's layout.

    Args:
        sh: (3, 9) RGB radiance SH, camera frame (rows R, G, B).
        direction: (3,) unit direction toward the light, camera frame.
        intensity: directional strength (facelight units).
        engine: "arkit", "webxr" or "threejs".
        scale: factor on coefficients and intensities (default pi, see the module doc).
        rotation: optional camera -> world rotation (3, 3).
        lumens_per_unit: ARKit ``primaryLightIntensity`` per facelight intensity unit (after ``scale``).

    Example:
        >>> len(convert_light(np.zeros((3, 9)), np.array([0, 0, 1.0]), 1.0, "webxr")["sphericalHarmonicsCoefficients"])
        27
    """
    s = np.asarray(sh, np.float64)
    if s.shape != (3, 9) or not np.all(np.isfinite(s)):
        raise InputError(f"sh must be finite 3x9 (RGB x degree-2 coefficients), got {s.shape}")
    s, d = to_engine_frame(s * scale, direction, rotation)
    n = np.linalg.norm(d)
    d = d / n if n > 0 else d
    rgb_int = np.linalg.norm(s[:, 1:4], axis=1) / C1  # per-channel directional strength
    f = lambda a: [float(x) for x in np.asarray(a, np.float64).ravel()]  # noqa: E731
    if engine == "threejs":
        return {"coefficients": [f(s[:, k]) for k in range(9)], "intensity": 1.0,
                "primaryLightDirection": f(d), "primaryLightIntensity": float(intensity * scale)}
    if engine == "webxr":
        return {"sphericalHarmonicsCoefficients": f(s.T),  # (9, 3) -> r0 g0 b0 r1 ...
                "primaryLightDirection": {"x": float(d[0]), "y": float(d[1]), "z": float(d[2]), "w": 0.0},
                "primaryLightIntensity": {"x": float(rgb_int[0]), "y": float(rgb_int[1]), "z": float(rgb_int[2]),
                                          "w": 1.0}}
    if engine == "arkit":
        return {"sphericalHarmonicsCoefficients": f(s),  # (3, 9) planes: r0..r8 g0..g8 b0..b8
                "primaryLightDirection": f(-d),  # the direction the light travels (assumption, module doc)
                "primaryLightIntensity": float(LUMA @ rgb_int * lumens_per_unit)}
    raise InputError(f"unknown engine {engine!r}: choose one of {', '.join(ENGINES)}")


def convert_file(path: str | os.PathLike, engine: str, out: str | os.PathLike | None = None,
                 scale: float = math.pi, rotation: np.ndarray | None = None) -> Path:
    """Convert a ``lighting.jsonl`` file; writes ``out`` (default ``<path stem>.<engine>.json`` beside it).
    ``rotation``: optional camera -> world rotation (3, 3) applied to every light (:func:`convert_light`)."""
    from facelight_torch.atomic import write_json

    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}: choose one of {', '.join(ENGINES)}")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read ({e})") from None
    lines = [x for x in text.splitlines() if x.strip()]
    if not lines:
        raise InputError(f"{p}: empty file (expected one JSON object per frame)")
    frames = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
            frame = int(row["frame"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise InputError(f"{p}: line {i + 1} is not a lighting record ({e})") from None
        entry = {"frame": frame, "t": row.get("t"), "face": bool(row.get("face", False))}
        if row.get("sh") is not None and row.get("direction") is not None:
            try:
                entry.update(convert_light(np.asarray(row["sh"], np.float64), np.asarray(row["direction"]),
                                           float(row.get("intensity") or 0.0), engine, scale, rotation))
            except (ValueError, TypeError) as e:
                raise InputError(f"{p}: line {i + 1}: bad light ({e})") from None
            entry["light"] = True
        else:
            entry["light"] = False
        frames.append(entry)
    target = Path(out) if out is not None else p.with_name(f"{p.stem}.{engine}.json")
    write_json(target, {"format": "facelight-light-export", "engine": engine, "scale": scale,
                        "rotation": None if rotation is None else np.asarray(rotation).tolist(),
                        "source": str(p), "frames": frames}, indent=None)
    return target


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``facelight convert``."""
    parser.add_argument("input", help="lighting.jsonl written by `facelight run`")
    parser.add_argument("--to", required=True, choices=ENGINES, help="target engine layout")
    parser.add_argument("--out", help="output JSON file (default: beside the input)")
    parser.add_argument("--scale", type=float, default=math.pi,
                        help="factor on the coefficients (default pi: engines shade with albedo/pi)")
    parser.add_argument("--rotation", help="camera -> world rotation as JSON 3x3 (default identity)")


def main(args: argparse.Namespace) -> int:
    """``facelight convert``."""
    rot = None
    if args.rotation:
        try:
            rot = np.asarray(json.loads(args.rotation), np.float64)
        except (json.JSONDecodeError, ValueError) as e:
            raise InputError(f"--rotation: not a JSON 3x3 matrix ({e})") from None
    if not (math.isfinite(args.scale) and args.scale > 0):
        raise InputError(f"--scale must be a positive number, got {args.scale}")
    target = convert_file(args.input, args.to, args.out, args.scale, rot)
    print(f"wrote {target}")
    return 0
