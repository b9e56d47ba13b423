"""``facelight demo``: the whole loop on the bundled recording with the bundled model, scored against its ground truth.

Runs :func:`facelight_torch.apps.video.run_video` on ``facelight_torch/data/demo/demo.mp4`` (a synthetic face under a
moving light, :mod:`facelight_torch.synth.recording`) with the recording's camera gamma (``recording.json``), writes the
run outputs (default ``./facelight-demo/``) and prints:

* direction error (deg) of the filtered and of the raw per-frame light against the true light direction: mean and
  median over the frames with a light;
* flicker on the static-light segment (frames 10 .. ``static_frames``; the first frames let the tracker and the
  filter settle): RMS angle to the segment's mean direction and RMS frame-to-frame change, filtered and raw;
* fps end to end and the per-stage milliseconds.

The figures are also written to ``DIR/demo_metrics.json``. Needs nothing outside the package (no SFM, no Yale B).

Example:
    $ facelight demo                       # -> ./facelight-demo/{augmented.mp4, lighting.jsonl, summary.json}
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from facelight_torch.errors import read_jsonl

__all__ = ["score_run", "run_demo", "configure_parser", "main"]

SETTLE_FRAMES = 10


YAW_BINS = ((0, 10), (10, 20), (20, 30), (30, 45), (45, 90))  # |yaw| deg of the true head pose


def score_run(lighting: list[dict], truth: list[dict], static_frames: int) -> dict:
    """Direction error and static-segment flicker of a run's ``lighting.jsonl`` rows against ground truth rows.

    Returns a dict: ``n``, ``mean_deg``, ``median_deg``, ``raw_mean_deg``, ``raw_median_deg``, ``flicker_deg``,
    ``flicker_raw_deg``, ``flicker_f2f_deg``, ``flicker_f2f_raw_deg`` (None where there is no data).
    """
    from facelight_torch.light.core import angle_deg
    from facelight_torch.light.temporal import flicker_deg

    gt = {int(g["frame"]): np.asarray(g["light_direction"], np.float64) for g in truth}
    err, raw, stat, stat_raw = [], [], [], []
    for row in lighting:
        i = int(row["frame"])
        if i not in gt:
            continue
        if row.get("direction") is not None:
            err.append(float(angle_deg(np.asarray(row["direction"]), gt[i])))
            if SETTLE_FRAMES <= i < static_frames:
                stat.append(row["direction"])
        if row.get("raw_direction") is not None:
            raw.append(float(angle_deg(np.asarray(row["raw_direction"]), gt[i])))
            if SETTLE_FRAMES <= i < static_frames:
                stat_raw.append(row["raw_direction"])

    def f2f(d) -> float | None:
        d = np.asarray(d, np.float64)
        return float(np.sqrt(np.mean(angle_deg(d[1:], d[:-1]) ** 2))) if len(d) > 2 else None

    def fl(d) -> float | None:
        return flicker_deg(np.asarray(d)) if len(d) > 2 else None

    m = lambda a, f: float(f(a)) if a else None  # noqa: E731
    # error by |yaw| of the recording's true head pose (truth "pose_deg" = yaw, pitch, roll)
    yaw = {int(g["frame"]): abs(float(g["pose_deg"][0])) for g in truth if g.get("pose_deg") is not None}
    by_yaw = {}
    for lo, hi in YAW_BINS:
        e = [float(angle_deg(np.asarray(r["direction"]), gt[int(r["frame"])])) for r in lighting
             if r.get("direction") is not None and int(r["frame"]) in gt and int(r["frame"]) in yaw
             and lo <= yaw[int(r["frame"])] < hi]
        by_yaw[f"{lo}-{hi}"] = {"n": len(e), "mean_deg": m(e, np.mean)}
    return {"n": len(err), "by_abs_yaw": by_yaw, "mean_deg": m(err, np.mean), "median_deg": m(err, np.median),
            "raw_mean_deg": m(raw, np.mean), "raw_median_deg": m(raw, np.median),
            "flicker_deg": fl(stat), "flicker_raw_deg": fl(stat_raw),
            "flicker_f2f_deg": f2f(stat), "flicker_f2f_raw_deg": f2f(stat_raw),
            "static_frames": [SETTLE_FRAMES, static_frames]}


def run_demo(out: str | os.PathLike = "facelight-demo", model: str | None = None, object_name: str = "nose",
             recording: str | os.PathLike | None = None, max_frames: int | None = None, progress: bool = True,
             video: bool = True, pipeline: bool = True, shadow: bool = True) -> dict:
    """Run the loop on the bundled (or given) recording and score it; returns {"summary", "metrics"}."""
    from facelight_torch.atomic import write_json
    from facelight_torch.synth.recording import demo_video_path, load_ground_truth, load_recording_info
    from facelight_torch.apps.video import run_video

    src = demo_video_path(recording)
    info = load_recording_info(recording)
    truth = load_ground_truth(recording)
    summary = run_video(src, out, model=model, object_name=object_name, max_frames=max_frames, video=video,
                        gamma=float(info["gamma"]), focal=float(info["focal_px"]), progress=progress,
                        pipeline=pipeline, shadow=shadow)
    metrics = score_run(read_jsonl(Path(out) / "lighting.jsonl", "lighting file"), truth,
                        int(info["static_frames"]))
    metrics.update(fps=summary["fps"], stage_ms=summary["stage_ms"], model_path=summary["model_path"],
                   encoder=summary["encoder"], frames=summary["frames"])
    write_json(Path(out) / "demo_metrics.json", metrics)
    return {"summary": summary, "metrics": metrics}


def _fmt(x, nd: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``facelight demo``."""
    parser.add_argument("--out", default="facelight-demo", help="output folder (default ./facelight-demo)")
    parser.add_argument("--model", help="model file (default: the bundled one)")
    parser.add_argument("--object", default="nose", choices=("nose", "glasses", "cap"),
                        help="virtual object (default nose)")
    parser.add_argument("--max-frames", type=int, help="stop after N frames")
    parser.add_argument("--no-pipeline", action="store_true", help="the sequential loop (see facelight run)")
    parser.add_argument("--no-shadow", action="store_true", help="no shadow of the object on the face")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    """``facelight demo``."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    r = run_demo(args.out, args.model, args.object, max_frames=args.max_frames, progress=not args.quiet,
                 pipeline=not args.no_pipeline, shadow=not args.no_shadow)
    m, s = r["metrics"], r["summary"]
    print(f"demo: {s['frames']} frames, {s['frames_with_face']} with a face; model {s['model_path']}")
    print(f"direction error vs ground truth: filtered mean {_fmt(m['mean_deg'])} deg, median "
          f"{_fmt(m['median_deg'])} deg (raw per-frame mean {_fmt(m['raw_mean_deg'])}, median "
          f"{_fmt(m['raw_median_deg'])})")
    print("direction error by |yaw| of the true head pose: " + ", ".join(
        f"{k} deg {_fmt(v['mean_deg'], 1)} (n={v['n']})" for k, v in m["by_abs_yaw"].items() if v["n"]))
    lo, hi = m["static_frames"]
    print(f"flicker, static light (frames {lo}-{hi - 1}): filtered {_fmt(m['flicker_deg'])} deg RMS about the mean, "
          f"{_fmt(m['flicker_f2f_deg'])} deg RMS frame to frame (raw {_fmt(m['flicker_raw_deg'])} / "
          f"{_fmt(m['flicker_f2f_raw_deg'])})")
    print(f"speed: {s['fps']:.1f} fps end to end at {s['width']}x{s['height']}; ms/frame "
          + ", ".join(f"{k} {v:.2f}" for k, v in s["stage_ms"].items()) + f"; encoder {s['encoder']}")
    print(f"outputs in {args.out}")
    return 0
