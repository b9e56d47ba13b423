"""``facelight evaluate video INPUT --static [--out DIR]``: how still the reported light is on a clip whose light
does not change (a real clip: no ground truth needed, only that the lamp stays put while the head moves).

INPUT is a video (it is run through ``facelight run`` without the video output, into ``DIR``) or the
``lighting.jsonl`` of an earlier run (so runs of other versions can be compared). From the camera-frame
``direction`` (filtered, what the user sees) and ``raw_direction`` (per frame) and the head pose:

* **spread**: mean angle (deg) of the direction to the clip's mean direction;
* **frame-to-frame**: RMS angle (deg) between consecutive frames' directions;
* **correlation** of the light's azimuth (``atan2(x, z)``) with the head yaw (``tracking.euler_angles``): a
  light that turns with the head correlates; a light in the right frame does not (also reported: the light's
  elevation against the head pitch).

Targets (issue 10): spread <= 4 deg, |correlation| <= 0.3, frame-to-frame <= 0.5 deg (filtered). Writes
``DIR/video_static.json`` and ``DIR/video_static.png`` (light azimuth / elevation and head yaw / pitch over time).

Example:
    facelight evaluate video ../shared/data/video/studio_talking_head.mp4 --static --out runs/studio
    facelight evaluate video runs/old/lighting.jsonl --static --out runs/old
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from facelight_torch.errors import InputError
from facelight_torch.light.core import angle_deg

__all__ = ["static_light_spread", "read_lighting", "run"]

TARGETS = {"spread_deg": 4.0, "abs_corr_yaw": 0.3, "frame_to_frame_deg": 0.5}


def read_lighting(path: str | Path) -> list[dict]:
    """The rows of a ``lighting.jsonl`` (one JSON object a line); a bad line is an error naming the line."""
    from facelight_torch.errors import read_jsonl

    return read_jsonl(path, "lighting file", allow_empty=True)


def _unit(v) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, np.float64)
    n = np.linalg.norm(a)
    return a / n if a.shape == (3,) and n > 1e-9 else None


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 1e-9 and np.std(b) > 1e-9 else 0.0


def _series_stats(d: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> dict:
    """d (N, 3) unit directions of consecutive frames, yaw and pitch (N,) deg."""
    if len(d) < 3:
        return {"frames": int(len(d)), "spread_deg": None, "frame_to_frame_deg": None, "corr_yaw": None}
    m = d.mean(0)
    m /= np.linalg.norm(m)
    az = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    el = np.degrees(np.arcsin(np.clip(d[:, 1], -1.0, 1.0)))
    return {"frames": int(len(d)), "spread_deg": float(angle_deg(d, m[None]).mean()),
            "frame_to_frame_deg": float(np.sqrt((angle_deg(d[1:], d[:-1]) ** 2).mean())), "corr_yaw": _corr(az, yaw),
            "corr_elevation_pitch": _corr(el, pitch),
            "mean_direction": m.tolist(), "azimuth_range_deg": [float(az.min()), float(az.max())]}


def static_light_spread(rows: list[dict]) -> dict:
    """The spread figures (see the module doc) of ``lighting.jsonl`` rows, for the filtered ``direction`` and
    the per-frame ``raw_direction``; frames without a face or light are left out."""
    from facelight_torch.face.tracking import euler_angles

    out: dict = {}
    series: dict = {}
    for key in ("direction", "raw_direction", "direction_head"):
        d, yaw, pitch, t = [], [], [], []
        for r in rows:
            u = _unit(r.get(key))
            pose = r.get("pose")
            if u is None or not pose:
                continue
            e = euler_angles(np.asarray(pose["rotation"], np.float64))
            d.append(u)
            yaw.append(e[0])
            pitch.append(e[1])
            t.append(float(r.get("t", len(t))))
        if not d:
            continue
        d, yaw = np.asarray(d), np.asarray(yaw)
        out[key] = _series_stats(d, yaw, np.asarray(pitch))
        series[key] = (np.asarray(t), d, yaw, np.asarray(pitch))
    if "direction" in out and out["direction"]["spread_deg"] is not None:
        f = out["direction"]
        out["targets"] = {"spread_deg": f["spread_deg"], "abs_corr_yaw": abs(f["corr_yaw"]),
                          "frame_to_frame_deg": f["frame_to_frame_deg"],
                          "met": bool(f["spread_deg"] <= TARGETS["spread_deg"]
                                      and abs(f["corr_yaw"]) <= TARGETS["abs_corr_yaw"]
                                      and f["frame_to_frame_deg"] <= TARGETS["frame_to_frame_deg"])}
    yaws = [euler_angles(np.asarray(r["pose"]["rotation"]))[0] for r in rows if r.get("pose")]
    out["frames"] = len(rows)
    out["head_yaw_range_deg"] = [float(min(yaws)), float(max(yaws))] if yaws else None
    out["_series"] = series
    return out


def _plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facelight_torch.atomic import atomic_path

    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for key, style in (("raw_direction", ":"), ("direction", "-")):
        if key not in res["_series"]:
            continue
        t, d, yaw, pitch = res["_series"][key]
        ax[0].plot(t, np.degrees(np.arctan2(d[:, 0], d[:, 2])), style, label=f"light azimuth ({key})")
        ax[0].plot(t, np.degrees(np.arcsin(np.clip(d[:, 1], -1, 1))), style, label=f"light elevation ({key})")
    if "direction" in res["_series"]:
        t, _, yaw, pitch = res["_series"]["direction"]
        ax[1].plot(t, yaw, label="head yaw")
        ax[1].plot(t, pitch, label="head pitch")
    ax[0].set_ylabel("camera frame, deg")
    ax[1].set_ylabel("head pose, deg")
    ax[1].set_xlabel("t, s")
    for a in ax:
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def run(args) -> int:
    """``facelight evaluate video`` (called from :mod:`facelight_torch.apps.evaluate`)."""
    from facelight_torch.atomic import ensure_writable_dir, write_json

    if not args.input:
        raise InputError("evaluate video needs INPUT (a video or a lighting.jsonl)")
    if not args.static:
        raise InputError("evaluate video measures a clip whose light does not change: pass --static")
    src = Path(args.input)
    if not src.exists():
        raise InputError(f"{src}: no such file")
    out = ensure_writable_dir(args.out) if args.out else None
    if src.suffix == ".jsonl":
        jsonl = src
    else:
        from facelight_torch.apps.video import run_video

        if out is None:
            raise InputError("evaluate video on a video needs --out DIR (the run's lighting.jsonl goes there)")
        run_video(src, out, model=args.model, video=False, gamma=args.gamma, progress=not args.quiet,
                  visibility=args.visibility)
        jsonl = out / "lighting.jsonl"
    rows = read_lighting(jsonl)
    res = static_light_spread(rows)
    if "direction" not in res:
        raise InputError(f"{jsonl}: none of its {len(rows)} frames has a face with a light and a pose: nothing to "
                         "measure")
    res["input"] = str(src)
    for key in ("direction", "raw_direction", "direction_head"):
        if key in res:
            f = res[key]
            if f["spread_deg"] is None:
                print(f"{key}: {f['frames']} frames, too few")
                continue
            print(f"{key:>14}: {f['frames']} frames; spread {f['spread_deg']:.2f} deg, frame-to-frame "
                  f"{f['frame_to_frame_deg']:.2f} deg, correlation of azimuth with head yaw {f['corr_yaw']:+.2f} "
                  f"(of elevation with head pitch {f['corr_elevation_pitch']:+.2f})")
    if res.get("head_yaw_range_deg"):
        print(f"head yaw {res['head_yaw_range_deg'][0]:+.1f} .. {res['head_yaw_range_deg'][1]:+.1f} deg")
    if "targets" in res:
        t = res["targets"]
        print(f"targets (spread <= 4, |corr| <= 0.3, frame-to-frame <= 0.5): {t['spread_deg']:.2f}, "
              f"{t['abs_corr_yaw']:.2f}, {t['frame_to_frame_deg']:.2f} -> {'met' if t['met'] else 'MISSED'}")
    if out is not None:
        _plot(res, out / "video_static.png")
        res.pop("_series")
        write_json(out / "video_static.json", res)
        print(f"wrote {out / 'video_static.json'}, {out / 'video_static.png'}")
    return 0
