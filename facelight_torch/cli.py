"""The ``facelight`` command line: sub-commands are loaded lazily from the module that owns them.

Each owning module provides ``configure_parser(parser: argparse.ArgumentParser) -> None`` and
``main(args: argparse.Namespace) -> int``. Expected errors (bad input, bad config) are raised as
:class:`FacelightError` or :class:`~facelight_torch.config.ConfigError` and printed as one line, no traceback.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

__all__ = ["main", "COMMANDS", "FacelightError"]

#: command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("facelight_torch.apps.demo", "run the whole loop on the bundled recording and print error and fps"),
    "run": ("facelight_torch.apps.video", "light virtual objects on a video, an image folder or a camera"),
    "evaluate": ("facelight_torch.apps.evaluate", "evaluate a model: yale (photographs), poses (pose x light renders), video (static-light spread)"),
    "train": ("train.cli", "fit a model from a YAML config"),
    "render-faces": ("facelight_torch.synth.render_faces", "render a synthetic face dataset with pyrender"),
    "export": ("export.cli", "export a model to ONNX and check it in onnxruntime"),
    "convert": ("facelight_torch.apps.convert", "convert lighting.jsonl to engine layouts"),
    "view": ("facelight_torch.apps.view", "a self-contained three.js page: the video beside objects lit by its light"),
    "bench": ("train.bench", "speed-vs-error report (fits a model per fold)"),
}


from facelight_torch.errors import FacelightError  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``facelight`` console script."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # the per-frame path is many small matrix products: one BLAS thread is faster and leaves cores to the
    # tracker and renderer (set OPENBLAS_NUM_THREADS yourself to override)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("GLOG_minloglevel", "2")
    parser = argparse.ArgumentParser(prog="facelight", description="Estimate scene lighting from a face.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    argv = sys.argv[1:] if argv is None else argv
    name = next((a for a in argv if not a.startswith("-")), None)
    for cmd, (mod, help_) in COMMANDS.items():
        p = sub.add_parser(cmd, help=help_, description=help_[:1].upper() + help_[1:] + ".")
        if cmd == name:
            module = importlib.import_module(mod)
            module.configure_parser(p)
            p.set_defaults(_module=module)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args._module.main(args) or 0)
    except FacelightError as e:
        print(f"facelight {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facelight {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
