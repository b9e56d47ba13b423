"""Temporal filtering of the per-frame light: no flicker under a static light, a moving light is still followed.

Method: a confidence-weighted **one-euro filter** (Casiez et al., CHI 2012) on the light's *shape* and a plain
one-euro filter on its *scale*:

* The light ``sh`` (C, K) (camera frame, rows R, G, B) is split into a scale ``s = |lum[0:4]|`` (the norm of the
  luminance's bands 0 and 1, i.e. ambient + dominant directional part) and a shape ``z = sh / s``. Exposure or
  intensity changes then change only ``s`` and do not look like a moving light; direction changes move ``z``.
* ``z`` (C*K numbers) is filtered by one exponential smoother whose cutoff adapts to the speed of the light:
  ``fc = min_cutoff + beta * |dz/dt|`` (``|dz/dt|`` itself smoothed with ``d_cutoff``), and
  ``alpha = 1 / (1 + 1 / (2 pi fc dt))``. A still light gets a low cutoff (strong smoothing, no flicker), a
  moving one a high cutoff (little lag). Each frame's step is scaled by its estimate's ``confidence`` (0..1,
  floored at ``min_confidence``), so dubious frames move the state less; unusable frames do not move it at all.
* ``log s`` is filtered the same way (its own ``min_cutoff`` / ``beta``), then ``sh_filtered = z_f * s_f``.
* The state is dropped after ``reset_after_s`` seconds without a usable estimate (a cut, the user left);
  the next usable frame then starts it afresh (no lag from a stale light).

Figures (``python -m facelight_torch.light.temporal --measure``, fixed synthetic sequences, 30 fps, 4 deg RMS raw
direction noise, see :func:`measure`): static-light flicker raw 3.88 -> 0.77 deg RMS; a 60 deg step is followed
to within 10 deg after 1 frame; a 15 deg/s sweep: mean error raw 3.55, filtered 2.64 deg. On the bundled demo
recording (``facelight demo``): static segment 1.90 -> 1.47 deg RMS about the mean (mostly the start-up
transient and the estimator's pose-dependent bias while the head turns), 1.14 -> 0.24 deg RMS frame to frame.

Example:
    >>> estimates = [model.estimate_image(frame, landmarks) for _ in range(3)]
    >>> f = LightFilter()
    >>> for t, est in enumerate(estimates):
    ...     sh_f = f.update(est.sh, est.confidence if est.usable else 0.0, t / 30.0)   # (C, K) or None
    >>> sh_f.shape
    (3, 25)
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numpy as np

from facelight_torch.errors import ConfigError, InputError
from facelight_torch.light.core import Estimate, angle_deg, dominant_direction, luminance

__all__ = ["FilterSettings", "LightFilter", "BroadGate", "filter_sequence", "direction_of", "flicker_deg",
           "lag_frames", "synthetic_sequence", "measure", "main"]


@dataclass
class FilterSettings:
    """Parameters of :class:`LightFilter` (cutoffs in Hz, speeds in shape units per second).

    ``min_cutoff`` sets the smoothing of a still light (lower = less flicker, more lag for slow drifts),
    ``beta`` how fast the cutoff grows with the light's speed (higher = less lag on fast moves).

    Example:
        >>> FilterSettings(min_cutoff=0.5).validate()
        >>> FilterSettings(min_cutoff=-1.0).validate()
        Traceback (most recent call last):
        ...
        facelight_torch.errors.ConfigError: filter min_cutoff must be > 0 Hz, got -1.0
    """

    min_cutoff: float = 0.2
    beta: float = 5.0
    d_cutoff: float = 1.0
    speed_deadband: float = 1.0
    scale_min_cutoff: float = 0.5
    scale_beta: float = 0.5
    min_confidence: float = 0.2
    reset_after_s: float = 1.0
    # ``auto``'s broad light in a stream (BroadGate): entered only after the broad rule has chosen it on every
    # usable frame for broad_hold_s seconds (until then the frame's single light, Estimate.single; 0 = every
    # frame's own choice), left only after the rule has chosen the single light on every usable frame for
    # broad_release_s (meanwhile the last broad light's difference to the single light is kept), and crossfaded
    # in SH space over broad_fade_s (0 = a jump)
    broad_hold_s: float = 0.2
    broad_release_s: float = 0.0
    broad_fade_s: float = 0.2

    def validate(self) -> None:
        """Raise ConfigError naming a bad field."""
        for n in ("min_cutoff", "d_cutoff", "scale_min_cutoff"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"filter {n} must be > 0 Hz, got {v!r}")
        for n in ("beta", "scale_beta", "reset_after_s", "speed_deadband", "broad_hold_s", "broad_release_s",
                  "broad_fade_s"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"filter {n} must be >= 0, got {v!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ConfigError(f"filter min_confidence must be in [0, 1], got {self.min_confidence!r}")


def _alpha(cutoff: float, dt: float) -> float:
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


def _norm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of a short vector (its own ``sqrt(v . v)``) without its Python-side checks."""
    return math.sqrt(float(v.dot(v)))


def _scale(sh: np.ndarray) -> float:
    return _norm(luminance(sh)[:4])


class LightFilter:
    """Stateful confidence-weighted one-euro filter of SH lights (see the module doc).

    Args:
        settings: :class:`FilterSettings` (default values are the measured defaults).

    Example:
        >>> f = LightFilter()
        >>> np.allclose(f.update(sh, 0.9, 0.0), sh)        # first usable frame: returned as is, (C, K) float64
        True
        >>> np.allclose(f.update(None, 0.0, 0.033), sh)    # no estimate: the held light (None if there never was one)
        True
    """

    def __init__(self, settings: FilterSettings | None = None) -> None:
        self.settings = settings or FilterSettings()
        self.settings.validate()
        self.reset()

    def reset(self) -> None:
        """Forget the state."""
        self._z: np.ndarray | None = None  # (C, K) shape
        self._dz: np.ndarray | None = None  # (C, K) smoothed derivative
        self._logs = 0.0
        self._dlogs = 0.0
        self._t_last: float | None = None  # time of the last state update
        self._t_seen: float | None = None  # time of the last usable frame
        self._out: np.ndarray | None = None
        self._scratch: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (z, z - z_f, dz/dt) buffers

    @property
    def value(self) -> np.ndarray | None:
        """The current filtered light (C, K) or None."""
        return None if self._out is None else self._out.copy()

    def update(self, sh: np.ndarray | None, confidence: float, t: float) -> np.ndarray | None:
        """Feed one frame at time ``t`` (seconds, increasing); returns the filtered light (C, K) or None.

        ``sh`` None, non-finite, zero scale or ``confidence <= 0`` counts as no estimate: the state is held
        (and dropped after ``reset_after_s``).
        """
        st = self.settings
        ok = sh is not None and confidence is not None and math.isfinite(float(confidence)) and confidence > 0
        if ok:
            x = np.asarray(sh, np.float64)
            if x.ndim == 1:
                x = x[None]
            ok = x.ndim == 2 and x.shape[1] >= 4 and bool(np.isfinite(x).all())
            s = _scale(x) if ok else 0.0
            ok = ok and s > 1e-9
        if not ok:
            if self._t_seen is not None and t - self._t_seen > st.reset_after_s:
                self.reset()
            return self.value
        if self._z is not None and self._z.shape != x.shape:
            self.reset()
        # the per-frame arithmetic below writes into buffers of this filter's own (the state's arrays and three
        # scratch arrays of the light's shape), in the same order as the expressions in the comments
        if self._scratch is None or self._scratch[0].shape != x.shape:
            self._scratch = (np.empty_like(x), np.empty_like(x), np.empty_like(x))
        z, diff, dz = self._scratch
        np.divide(x, s, out=z)  # z = x / s
        logs = math.log(s)
        w = max(float(confidence), st.min_confidence) if confidence < 1 else 1.0
        if self._z is None or self._t_last is None or t <= self._t_last:
            if self._z is None:
                self._z, self._dz, self._logs, self._dlogs = z.copy(), np.zeros_like(z), logs, 0.0
                self._t_last = self._t_seen = float(t)
                self._out = self._z * math.exp(self._logs)
                return self.value
            dt = 1.0 / 30.0  # repeated time stamp: assume a nominal frame period
        else:
            dt = float(t) - self._t_last
        # shape
        a_d = _alpha(st.d_cutoff, dt)
        np.subtract(z, self._z, out=diff)  # z - z_f (used twice: z_f changes only at the end)
        np.divide(diff, dt, out=dz)  # dz = (z - z_f) / dt
        np.subtract(dz, self._dz, out=dz)
        np.multiply(dz, a_d * w, out=dz)
        np.add(self._dz, dz, out=self._dz)  # dz_f = dz_f + a_d w (dz - dz_f)
        # speed of the dominant direction only (luminance band 1): the other coefficients' noise would
        # otherwise read as motion and open the filter
        speed = _norm(luminance(self._dz)[1:4])
        a = _alpha(st.min_cutoff + st.beta * max(0.0, speed - st.speed_deadband), dt) * w
        np.multiply(diff, a, out=diff)
        np.add(self._z, diff, out=self._z)  # z_f = z_f + a (z - z_f)
        # scale
        dl = (logs - self._logs) / dt
        self._dlogs += a_d * w * (dl - self._dlogs)
        a_s = _alpha(st.scale_min_cutoff + st.scale_beta * abs(self._dlogs), dt) * w
        self._logs += a_s * (logs - self._logs)
        self._t_last = self._t_seen = float(t)
        if self._out is None or self._out.shape != self._z.shape:
            self._out = np.empty_like(self._z)
        np.multiply(self._z, math.exp(self._logs), out=self._out)  # z_f exp(log s_f)
        return self.value


class BroadGate:
    """Temporal evidence for ``auto``'s model switch in a stream, with hysteresis and a crossfade.

    Per usable frame the broad rule has chosen the broad light (the estimate carries its single light,
    :attr:`Estimate.single`) or the single light. The gate is *off* (the frame's single light is used) until the
    rule has chosen the broad light on every usable frame of at least the last ``hold_s`` seconds (or at once while
    the broad light still has a weight, fading out); it is then *on* until the rule has chosen the single light on
    every usable frame of at least the last ``release_s`` seconds.
    What is used moves between the two over ``fade_s`` seconds: ``sh = single.sh + w (broad.sh - single.sh)``,
    the weight ``w`` stepping toward 1 (on) or 0 (off) by ``dt / fade_s`` per frame (``fade_s = 0``: a jump). On a
    frame without a broad light (the rule chose the single light while the gate is on or fading out) the difference
    ``broad.sh - single.sh`` of the last broad frame is kept (head frame: a few frames of head turn at most).
    Frames without a usable estimate change nothing; a gap longer than ``max(hold_s, release_s, fade_s)`` without one
    starts afresh (off, ``w = 0``). A per-frame rule switches on runs of single-light frames (noise near its
    thresholds); an environment keeps its broad light for as long as it lasts. A crossfaded estimate's ``model``
    is ``"<single>+<broad>"`` (e.g. ``single+lobes``), its ``confidence`` the blend of the two.

    Example:
        >>> from facelight_torch.light.core import Estimate
        >>> one = Estimate(np.ones((3, 9)), np.array([0.0, 0.0, 1.0]), 1.0, 1.0, 0.9, True, model="single")
        >>> broad = Estimate(2 * np.ones((3, 9)), one.direction, 1.0, 1.0, 0.8, True, model="lobes", single=one)
        >>> g = BroadGate(hold_s=0.05)
        >>> [g.select(e, t / 30).model for t, e in enumerate([broad, broad, broad, one, broad])]
        ['single', 'single', 'lobes', 'single', 'single']
        >>> g = BroadGate(hold_s=0.05, release_s=0.05, fade_s=0.1)     # 3 frames each way
        >>> [round(float(g.select(e, t / 30).sh[0, 0]), 2) for t, e in enumerate([broad] * 5 + [one] * 5)]
        [1.0, 1.0, 1.33, 1.67, 2.0, 2.0, 2.0, 1.67, 1.33, 1.0]
    """

    def __init__(self, hold_s: float = 0.2, release_s: float = 0.0, fade_s: float = 0.0) -> None:
        for name, v in (("broad_hold_s", hold_s), ("broad_release_s", release_s), ("broad_fade_s", fade_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        self.hold_s, self.release_s, self.fade_s = float(hold_s), float(release_s), float(fade_s)
        self.reset()

    @classmethod
    def from_settings(cls, settings: FilterSettings) -> "BroadGate":
        """The gate of a :class:`FilterSettings` (``broad_hold_s``, ``broad_release_s``, ``broad_fade_s``)."""
        return cls(settings.broad_hold_s, settings.broad_release_s, settings.broad_fade_s)

    def reset(self) -> None:
        """Forget the state (off, no weight, no kept difference)."""
        self._since: float | None = None  # time of the first frame of the current run of broad choices
        self._single_since: float | None = None  # ... of the current run of single choices
        self._last: float | None = None  # time of the last usable frame
        self._on = False
        self._w = 0.0
        self._delta: np.ndarray | None = None  # (C, K) broad - single of the last broad frame, head frame
        self._broad_model = ""

    @property
    def weight(self) -> float:
        """The broad light's current weight ``w`` (0 = the single light, 1 = the broad light)."""
        return self._w

    def select(self, est: Estimate | None, t: float) -> Estimate | None:
        """The estimate to use for the frame at time ``t`` (seconds): ``est``, its single light ``est.single``, or
        (while crossfading or releasing) a blend of the two."""
        if est is None or not est.usable:
            return est
        t = float(t)
        dt = 0.0 if self._last is None else t - self._last
        if self._last is not None and dt > max(self.hold_s, self.release_s, self.fade_s) + 1e-9:
            self.reset()  # a gap without estimates: start again
            dt = 0.0
        self._last = t
        single = getattr(est, "single", None)
        broad = single is not None
        if not broad and est.model not in ("single", ""):
            return est  # another model's estimate without a fallback (not the broad rule's): used as is
        if broad:
            self._single_since = None
            if self._since is None:
                self._since = t
            self._delta = np.asarray(est.sh, np.float64) - np.asarray(single.sh, np.float64)
            self._broad_model = est.model
            if not self._on and (t - self._since >= self.hold_s - 1e-9 or self._w > 0.0):  # fading out: back at once
                self._on = True
        else:
            single = est
            self._since = None
            if self._single_since is None:
                self._single_since = t
            if self._on and t - self._single_since >= self.release_s - 1e-9:
                self._on = False
        if self.fade_s <= 0:
            self._w = 1.0 if self._on else 0.0
        else:  # one step per frame (a nominal 1/30 s on the first frame or a repeated time stamp)
            step = (dt if dt > 0 else 1.0 / 30.0) / self.fade_s
            w = self._w + step if self._on else self._w - step
            self._w = 1.0 if w > 1.0 - 1e-9 else 0.0 if w < 1e-9 else w
        if self._w <= 0.0 or self._delta is None:
            return single
        if self._w >= 1.0 and broad:
            return est
        w = self._w
        conf = float(single.confidence) + (w * (float(est.confidence) - float(single.confidence)) if broad else 0.0)
        name = f"{single.model or 'single'}+{self._broad_model}" if w < 1.0 else self._broad_model
        return replace(single, sh=np.asarray(single.sh, np.float64) + w * self._delta, confidence=conf, model=name,
                       single=single)


def filter_sequence(sh: np.ndarray, confidence: np.ndarray | None = None, fps: float = 30.0,
                    settings: FilterSettings | None = None) -> np.ndarray:
    """Filter a whole sequence (T, C, K) (NaN rows = no estimate); returns (T, C, K), NaN before the first usable
    frame.

    Example:
        >>> noisy_sh, _ = synthetic_sequence("static", frames=30)
        >>> out = filter_sequence(noisy_sh, np.ones(len(noisy_sh)), fps=30)
        >>> out.shape
        (30, 3, 9)
    """
    x = np.asarray(sh, np.float64)
    if x.ndim != 3:
        raise InputError(f"sh sequence must be (T, C, K), got {x.shape}")
    c = np.ones(len(x)) if confidence is None else np.asarray(confidence, np.float64)
    if c.shape != (len(x),):
        raise InputError(f"confidence must be ({len(x)},), got {c.shape}")
    f = LightFilter(settings)
    out = np.full_like(x, np.nan)
    for i in range(len(x)):
        usable = bool(np.all(np.isfinite(x[i])))
        v = f.update(x[i] if usable else None, float(c[i]) if usable else 0.0, i / fps)
        if v is not None:
            out[i] = v
    return out


# ---------------------------------------------------------------------------------------------------------------
# measurements


def direction_of(sh: np.ndarray) -> np.ndarray:
    """Dominant directions (..., 3) of lights (..., C, K) (luminance of RGB) or (..., K); zero where undefined.

    Example:
        >>> direction_of(np.array([0.0, 0.0, 0.0, 1.0]))      # band 1 along x
        array([1., 0., 0.])
    """
    return dominant_direction(luminance(sh))


def flicker_deg(directions: np.ndarray) -> float:
    """Flicker of a direction sequence (N, 3) under a static light: RMS angle (deg) to the mean direction.

    (For white jitter this is the frame-to-frame std; rows of zeros are ignored.)
    :class:`~facelight_torch.errors.InputError` unless ``directions`` is (N, 3).

    Example:
        >>> flicker_deg(np.array([[0.0, 0.0, 1.0]] * 3))
        0.0
    """
    d = _directions(directions, "directions")
    d = d[np.linalg.norm(d, axis=1) > 0.5]
    if len(d) < 2:
        return float("nan")
    m = d.mean(0)
    m /= max(np.linalg.norm(m), 1e-12)
    return float(np.sqrt(np.mean(angle_deg(d, m[None]) ** 2)))


def _directions(d: np.ndarray, name: str) -> np.ndarray:
    """``d`` as a float64 (N, 3) array, or InputError naming ``name`` and its shape."""
    a = np.asarray(d, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must be a sequence of directions (N, 3), got {a.shape}")
    return a


def lag_frames(directions: np.ndarray, target: np.ndarray, start: int, tol_deg: float = 10.0) -> int:
    """Frames after ``start`` until ``directions`` (N, 3) come within ``tol_deg`` of ``target`` (3,) and stay
    there for 3 frames; ``N - start`` if never. :class:`~facelight_torch.errors.InputError` for other shapes.

    Example:
        >>> d = np.array([[1.0, 0.0, 0.0]] * 3 + [[0.0, 0.0, 1.0]] * 4)        # reaches +z at frame 3
        >>> lag_frames(d, np.array([0.0, 0.0, 1.0]), start=1)
        2
    """
    target = np.asarray(target)
    if target.shape != (3,):
        raise InputError(f"target must be one direction (3,), got {target.shape}")
    e = angle_deg(_directions(directions, "directions")[start:], target[None])
    inside = e <= tol_deg
    for i in range(len(e)):
        if inside[i:i + 3].all():
            return i
    return len(e)


def _light(d: np.ndarray, intensity: float = 1.0, ambient: float = 0.3, degree: int = 2) -> np.ndarray:
    from facelight_torch.light.sh import sh_basis_np

    k = (degree + 1) ** 2
    e = intensity * sh_basis_np(np.asarray(d, np.float64)[None], degree)[0]
    e[0] += ambient
    return np.repeat(e[None, :k], 3, axis=0)


def synthetic_sequence(kind: str, frames: int = 150, noise_deg: float = 4.0, seed: int = 0, degree: int = 2
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A fixed noisy light sequence: (sh (T, 3, K), true directions (T, 3)).

    ``kind``: "static" (light fixed at azimuth 30, elevation 20 deg), "step" (a 60 deg azimuth step at frame
    T/2), "sweep" (azimuth -60..60 deg over the sequence). Noise: Gaussian on the band-1 direction
    (``noise_deg`` RMS angle), 3 % on the scale, 2 % on the other coefficients, so the raw estimate jitters like
    the estimator's output.

    Example:
        >>> sh, true = synthetic_sequence("step", frames=10, degree=1)
        >>> sh.shape, true.shape, bool(flicker_deg(direction_of(sh[:5])) < 10.0)
        ((10, 3, 4), (10, 3), True)
    """
    from facelight_torch.light.sh import azel_to_direction

    rng = np.random.default_rng(seed)
    if kind == "static":
        az = np.full(frames, 30.0)
    elif kind == "step":
        az = np.where(np.arange(frames) < frames // 2, -30.0, 30.0)
    elif kind == "sweep":
        az = np.linspace(-60.0, 60.0, frames)
    else:
        raise InputError(f"unknown sequence kind {kind!r}: static, step or sweep")
    true = azel_to_direction(az, np.full(frames, 20.0)).numpy()
    out = []
    sig = math.radians(noise_deg) / math.sqrt(2.0)  # per tangent axis
    for d in true:
        noisy = d + sig * rng.standard_normal(3)
        noisy -= (noisy @ d - 1.0) * d * 0  # keep it simple: renormalised below
        noisy /= np.linalg.norm(noisy)
        e = _light(noisy, intensity=1.0 + 0.03 * rng.standard_normal(), degree=degree)
        e[:, 4:] += 0.02 * rng.standard_normal(e[:, 4:].shape)
        out.append(e)
    return np.asarray(out), true


def measure(settings: FilterSettings | None = None, noise_deg: float = 4.0, seed: int = 0,
            verbose: bool = True) -> dict:
    """Flicker (static light) and lag (60 deg step) of raw vs filtered lights on fixed synthetic sequences.

    Returns ``{"flicker_raw_deg", "flicker_deg", "lag_frames", "lag_raw_frames", "sweep_error_deg",
    "sweep_raw_error_deg"}``.
    """
    sh, true = synthetic_sequence("static", 150, noise_deg, seed)
    f = filter_sequence(sh, settings=settings)
    warm = 15
    res = {"flicker_raw_deg": flicker_deg(direction_of(sh)[warm:]),
           "flicker_deg": flicker_deg(direction_of(f)[warm:])}
    sh, true = synthetic_sequence("step", 120, noise_deg, seed + 1)
    f = filter_sequence(sh, settings=settings)
    res["lag_frames"] = lag_frames(direction_of(f), true[-1], 60)
    res["lag_raw_frames"] = lag_frames(direction_of(sh), true[-1], 60)
    sh, true = synthetic_sequence("sweep", 240, noise_deg, seed + 2)  # 120 deg in 8 s: 15 deg/s
    f = filter_sequence(sh, settings=settings)
    res["sweep_error_deg"] = float(np.mean(angle_deg(direction_of(f), true)[warm:]))
    res["sweep_raw_error_deg"] = float(np.mean(angle_deg(direction_of(sh), true)[warm:]))
    if verbose:
        print(f"static light ({noise_deg:g} deg raw noise, 30 fps): flicker raw {res['flicker_raw_deg']:.2f} deg "
              f"-> filtered {res['flicker_deg']:.2f} deg RMS")
        print(f"60 deg step: filtered within 10 deg after {res['lag_frames']} frames "
              f"(raw {res['lag_raw_frames']})")
        print(f"sweep 15 deg/s: mean direction error raw {res['sweep_raw_error_deg']:.2f} deg, "
              f"filtered {res['sweep_error_deg']:.2f} deg")
    return res


def main(argv: list[str] | None = None) -> int:
    """``python -m facelight_torch.light.temporal --measure [--noise DEG]``."""
    p = argparse.ArgumentParser(prog="python -m facelight_torch.light.temporal", description=__doc__.splitlines()[0])
    p.add_argument("--measure", action="store_true", help="print flicker and lag on synthetic sequences")
    p.add_argument("--noise", type=float, default=4.0, help="raw per-frame direction noise, deg RMS")
    p.add_argument("--min-cutoff", type=float, default=FilterSettings.min_cutoff)
    p.add_argument("--beta", type=float, default=FilterSettings.beta)
    a = p.parse_args(argv)
    if not a.measure:
        p.print_help()
        return 0
    measure(FilterSettings(min_cutoff=a.min_cutoff, beta=a.beta), noise_deg=a.noise)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
