"""``facelight train --config configs/NAME.yaml --out DIR``: fit a model, optionally cross-validate it.

Writes ``DIR/model.npz`` (the checkpoint), ``DIR/metadata.json`` (data, J, L, solver, version, config) and,
with ``cv.folds >= 2``, ``DIR/cv.json`` (subject-disjoint cross-validation: every fold re-builds the candidate
positions and fits on the other subjects only). Each file is written to a temporary name and renamed.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from facelight_torch.config import load_config

from .config import TrainConfig
from .pipeline import cross_validate, debias_landmarks, ensure_rendered, load_training_data, train

__all__ = ["configure_parser", "main", "train", "load_training_data", "cross_validate", "debias_landmarks",
           "ensure_rendered"]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML config (see configs/)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(TrainConfig, args.config)
    train(cfg, Path(args.out), progress=not args.quiet)
    return 0
