"""The refinement experiment (``python -m train.refine_study --evaluate [--config configs/refine.yaml]``):
subject-disjoint before/after figures of :func:`train.refine.refine_model` on Yale B.

Kept apart from :mod:`train.refine` (the method) so that the method does not import the pipeline that calls it.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from facelight_torch.config import load_config

from .config import TrainConfig
from .pipeline import fit_fold, load_training_data
from .refine import refine_model

__all__ = ["evaluate_refinement", "main"]


def _angles(model, obs) -> np.ndarray:
    from train.fit import evaluate_observations

    r = evaluate_observations(model, obs)
    return r["angle"][~r["flagged"]]


def evaluate_refinement(config: str | Path = "configs/refine.yaml", test_every: int = 4, unlabeled_every: int = 4,
                        progress: bool = False) -> dict:
    """Subject-disjoint before/after experiment on Yale B (numpy estimator on the held-out subjects).

    Subjects sorted; every ``test_every``-th is held out for testing, of the rest every ``unlabeled_every``-th
    gives unlabeled faces (photometric term only), the others are labelled (closed-form fit and refinement).
    """
    cfg = load_config(TrainConfig, config)
    lm, observations, person, _ = load_training_data(cfg, progress)
    subjects = sorted(np.unique(person))
    test = subjects[::test_every]
    rest = [s for s in subjects if s not in test]
    unl = rest[::unlabeled_every]
    lab = [s for s in rest if s not in unl]
    fit_mask = np.isin(person, lab)
    model, _ = fit_fold(cfg, lm, observations, person, fit_mask, {"name": "refine-eval"})
    obs = observations(model.positions)
    te = np.isin(person, test)
    res = {"test_subjects": test, "unlabeled_subjects": unl, "labeled_subjects": lab}

    def summary(m) -> dict:
        a = _angles(m, obs.subset(te))
        return {"n": int(len(a)), "mean_deg": float(a.mean()), "median_deg": float(np.median(a)),
                "over_25_pct": float(100 * (a > 25).mean())}

    res["closed_form"] = summary(model)
    train_mask = np.isin(person, lab + unl)
    sub = obs.subset(train_mask)
    labeled = np.isin(sub.person, lab)
    for name, w in (("refined_labeled_only", 0.0), ("refined_with_unlabeled", max(cfg.refine.unlabeled_weight, 1.0))):
        rc = replace(cfg.refine, unlabeled_weight=w)
        m2 = refine_model(model, replace(cfg, refine=rc), sub if w > 0 else obs.subset(fit_mask),
                          labeled if w > 0 else None, progress)
        res[name] = {**summary(m2), "refine": {k: v for k, v in m2.meta["refine"].items()}}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.refine_study", description=__doc__.splitlines()[0])
    ap.add_argument("--evaluate", action="store_true", help="subject-disjoint before/after experiment on Yale B")
    ap.add_argument("--config", default="configs/refine.yaml")
    ap.add_argument("--json", default=None, help="write the result here")
    a = ap.parse_args(argv)
    if not a.evaluate:
        ap.print_help()
        return 2
    torch.set_num_threads(1)
    r = evaluate_refinement(a.config, progress=False)
    print(f"test subjects {r['test_subjects']}; unlabeled {r['unlabeled_subjects']}")
    for k in ("closed_form", "refined_labeled_only", "refined_with_unlabeled"):
        v = r[k]
        print(f"  {k:24s} n={v['n']:4d}  mean {v['mean_deg']:.2f}  median {v['median_deg']:.2f}  "
              f">25 deg {v['over_25_pct']:.2f} %")
    if a.json:
        from facelight_torch.atomic import write_json

        write_json(a.json, r)
    return 0


if __name__ == "__main__":
    from facelight_torch.errors import one_line_errors

    with one_line_errors("python -m train.refine_study"):
        sys.exit(main())
