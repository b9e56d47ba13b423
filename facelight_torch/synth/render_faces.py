"""``facelight render-faces``: render (or resume) a synthetic face data set (see :mod:`facelight_torch.synth.driver`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from facelight_torch.config import ConfigError, load_config
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.driver import render_dataset

__all__ = ["configure_parser", "main"]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``facelight render-faces``."""
    parser.add_argument("--config", required=True, help="YAML config (see configs/synthetic.yaml)")
    parser.add_argument("--out", required=True, help="output folder (resumed if it holds a partial render)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes, each with its own EGL renderer (default 1; with --ray and no "
                             "ADDRESS: the local Ray's CPUs, default all cores)")
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="run the shards on Ray (one render actor per CPU): on the cluster at ADDRESS (e.g. auto, HEAD_IP:6379), "
                             "or on a local Ray with the machine's cores when ADDRESS is omitted "
                             '(needs pip install "facelight[cluster]")')
    parser.add_argument("--limit", type=int, default=None, help="render only the first N images")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--model-dir", default=None, help="SFM folder (default: shared_dir()/facemodels/sfm)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    """Run ``facelight render-faces``; prints one summary line with the throughput."""
    cfg = load_config(SyntheticConfig, args.config)
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {args.seed}")
        cfg.seed = int(args.seed)
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    use_ray = args.ray is not None
    if use_ray:
        from facelight_torch.synth.ray_engine import import_ray

        import_ray()  # a one-line error saying how to install it, before anything is written
    workers = args.workers if args.workers is not None else (0 if use_ray else 1)
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit must be >= 1, got {args.limit}")
    res = render_dataset(cfg, args.out, workers=workers, limit=args.limit, model_dir=args.model_dir,
                         progress=not args.no_progress, ray=use_ray, ray_address=args.ray or None)
    n, secs, start = res["rendered"], res["seconds"], res["startup_seconds"]
    if n == 0:
        print(f"render-faces: nothing to render, all {len(res['shards'])} shards of {res['num_images']} images are "
              f"finished and verified: {Path(args.out) / 'manifest.json'}")
        return 0
    kept = len(res["shards"])
    rate = n / secs if secs > 0 else float("nan")
    steady = n / (secs - start) if secs - start > 0 else float("nan")
    state = "complete" if res["complete"] else "incomplete"
    print(f"render-faces: {n} faces rendered in {secs:.1f} s = {rate:.1f} faces/s "
          f"({steady:.1f} faces/s after {start:.1f} s start-up, {res['slots']} worker(s), {res['engine']}, "
          f"{res['pieces']} pieces, worker CPU {1e3 * res['cpu_seconds'] / n:.0f} ms/face); "
          f"{res['num_images']} images in {kept} shards, {state}: {Path(args.out) / 'manifest.json'}")
    return 0
