"""Nested subject-disjoint cross-validation: one recipe setting chosen inside each outer fold, never on its
held-out subjects.

A setting picked by the outer CV's own figure (the lowest of several runs on the same 28 Yale B subjects) makes
that figure optimistic. Here every outer fold chooses the setting by an inner CV over its *training* subjects
only (the same recipe, ``inner_folds`` subject-disjoint folds of them, the pooled mean angle: the issue's
figure), then fits the outer fold with the winner. The outer CV of those fold models is the honest estimate of
"the recipe with the setting chosen this way".

``python -m train.nested_cv --config C --key fit.degree --values 4 5 6 --out DIR`` writes the outer fold models
to ``DIR/folds`` (re-score them with ``python -m train.pipeline --rescore DIR/folds --config C``), the choice
per fold and the outer figures to ``DIR/nested.json``, and prints both. Yale B data only. On 2 cores about
40 s per fit (the default recipe with its refinement), i.e. ``folds x (values x inner_folds + 1)`` fits.

Example:
    >>> from train.config import TrainConfig
    >>> with_value(TrainConfig(), "fit.degree", 5).fit.degree
    5
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import yaml

from facelight_torch.errors import ConfigError, one_line_errors

__all__ = ["with_value", "nested_cv"]


def with_value(cfg, key: str, value):
    """``cfg`` (a :class:`~train.config.TrainConfig`) with the dotted ``key`` (``section.field``) set to
    ``value``; raises :class:`ConfigError` naming the key when it is not a field. The section's own checks
    (``__post_init__``) run again on the new value."""
    section, _, name = key.partition(".")
    sub = getattr(cfg, section, None)
    if not name or sub is None or not dataclasses.is_dataclass(sub) or name not in {f.name for f in dataclasses.fields(sub)}:
        raise ConfigError(f"--key {key!r}: expected SECTION.FIELD of the training config (e.g. fit.degree)")
    return dataclasses.replace(cfg, **{section: dataclasses.replace(sub, **{name: value})})


def nested_cv(cfg, key: str, values: list, out: Path, inner_folds: int = 3, only: list[int] | None = None,
              progress: bool = True) -> dict:
    """The outer folds of ``cfg.cv.folds``; in each, an inner ``inner_folds``-fold CV over its training subjects
    for every value of ``key`` (the lowest pooled mean wins; a tie goes to the earlier value), then the outer
    fold fitted with the winner and saved as ``out/folds/fold_K.npz``, its inner means and choice as
    ``out/inner_K.json``. ``only``: these outer folds alone (separate processes: the cores); when every outer
    fold's files are there, the outer CV of the chosen fold models (:func:`~train.pipeline.rescore_cv`) is added.
    Returns {"choices": [...], "inner": [{value: mean}], "outer": that CV or None}."""
    from tqdm import tqdm

    from facelight_torch.atomic import write_json

    from .pipeline import cross_validate, cv_folds, load_training_data, rescore_cv

    if cfg.data.source != "yale":
        raise ConfigError(f"nested CV needs Yale B data alone (data.source: yale), got {cfg.data.source!r}")
    if key.startswith("cv.") or key == "data.subjects":
        raise ConfigError(f"--key {key}: the outer and inner folds are made from it; choose another setting")
    if len(values) < 2:
        raise ConfigError(f"--values: give at least two values of {key}, got {values!r}")
    cfgs = [with_value(cfg, key, v) for v in values]
    _, _, person, _ = load_training_data(cfg, progress=False)
    outer = cv_folds(cfg, person)
    subjects = sorted(np.unique(person).tolist())
    todo = range(len(outer)) if only is None else only
    if any(not 0 <= k < len(outer) for k in todo):
        raise ConfigError(f"--outer {list(todo)}: folds are 0..{len(outer) - 1}")
    steps = tqdm(total=len(todo) * (len(values) + 1), desc="nested cv", disable=not progress, unit="cv")
    for k in todo:
        test = outer[k]
        train = [s for s in subjects if s not in test]
        means = {}
        for v, c in zip(values, cfgs):
            ci = dataclasses.replace(c, data=dataclasses.replace(c.data, subjects=train),
                                     cv=dataclasses.replace(c.cv, folds=inner_folds))
            lm, obs, per, _ = load_training_data(ci, progress=False)
            means[v] = float(cross_validate(ci, lm, obs, per, progress=False, per_image=False)["mean_deg"])
            steps.update()
        best = min(values, key=lambda v: means[v])  # min keeps the first of equal values
        c = cfgs[values.index(best)]
        lm, obs, per, _ = load_training_data(c, progress=False)
        cross_validate(c, lm, obs, per, progress=False, save_dir=out / "folds", only=k)
        write_json(out / f"inner_{k}.json", {"key": key, "choice": best, "inner": {str(v): m for v, m in means.items()}})
        steps.update()
        steps.write(f"outer fold {k}: inner means " + ", ".join(f"{v}: {m:.3f}" for v, m in means.items())
                    + f" -> {key} = {best}")
    steps.close()
    done = [json.loads((out / f"inner_{k}.json").read_text()) if (out / f"inner_{k}.json").is_file() else None
            for k in range(len(outer))]
    complete = all(d is not None and d["key"] == key for d in done) and all(
        (out / "folds" / f"fold_{k}.npz").is_file() for k in range(len(outer)))
    result = {"key": key, "values": values, "inner_folds": inner_folds,
              "choices": [d["choice"] if d else None for d in done], "inner": [d["inner"] if d else None for d in done],
              "outer": rescore_cv(cfg, out / "folds", progress=False) if complete else None}
    if complete:
        write_json(out / "nested.json", result)
    return result


def main(argv: list[str] | None = None) -> int:
    """``python -m train.nested_cv --config C --key SECTION.FIELD --values V1 V2 ... --out DIR [--inner-folds 3]``."""
    from facelight_torch.config import load_config

    from .config import TrainConfig
    from .pipeline import format_cv

    ap = argparse.ArgumentParser(prog="python -m train.nested_cv", description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True, help="the training recipe (Yale B)")
    ap.add_argument("--key", required=True, help="the setting chosen per outer fold, SECTION.FIELD (e.g. fit.degree)")
    ap.add_argument("--values", nargs="+", required=True, help="its candidate values (YAML scalars), default first")
    ap.add_argument("--inner-folds", type=int, default=3, help="subject-disjoint folds of each outer training set")
    ap.add_argument("--out", type=Path, required=True, help="folder for folds/fold_K.npz and nested.json")
    ap.add_argument("--outer", type=int, nargs="*", help="only these outer folds (default all; one process each)")
    a = ap.parse_args(argv)
    os.environ.setdefault("GLOG_minloglevel", "2")
    with one_line_errors("python -m train.nested_cv"):
        if a.inner_folds < 2:
            raise ConfigError(f"--inner-folds must be >= 2, got {a.inner_folds}")
        r = nested_cv(load_config(TrainConfig, a.config), a.key, [yaml.safe_load(v) for v in a.values], a.out,
                      a.inner_folds, a.outer)
    print(f"{a.key} chosen per outer fold by the inner CV: {r['choices']}")
    if r["outer"] is None:
        print("outer CV: not every outer fold is done yet (run the others with --outer, then this again)")
    else:
        print(format_cv(r["outer"]))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
