"""Sim-to-real report: a model fitted on renders only, evaluated on real Yale B photographs, with ablations.

``python -m facelight_torch.train.sim2real --out reports`` (about 35 min on 2 shared cores, most of it rendering)
runs, in order, and writes ``reports/sim2real.md``, ``reports/sim2real.json`` and ``reports/figures/*.png``:

1. the synthetic-only model: ``configs/synthetic-only.yaml`` on ``configs/synthetic-train.yaml``'s renders
   (rendered first if needed), evaluated on all 28 Yale B subjects (``facelight evaluate yale``'s code path);
2. the real-face reference: ``configs/yale.yaml`` with its 4-fold subject-disjoint cross-validation;
3. re-fits on the same renders that change one training choice (landmarks detected / projected / debiased, no
   gamma linearisation, SH degree) and estimator solvers on the synthetic-only model;
4. ablations (``configs/synthetic-ablations.yaml``): small render sets with one render switch changed, each
   re-fitted with the synthetic-only training settings and evaluated on Yale B, beside the same-size baseline;
5. RTF maps (the paper's Figure 1(d): each SH coefficient of every position's RTF as a coloured dot at the
   position's canonical location, real beside synthetic) and the per-position cosine between the synthetic RTFs
   and real RTFs re-fitted on Yale B at the same positions.

Renders and models go to ``--runs`` (default ``runs/sim2real``, git-ignored); finished renders and trainings are
reused when their outputs exist (``--fresh`` re-trains).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json
from facelight_torch.config import ConfigError, from_dict, load_config, shared_dir, to_dict
from facelight_torch.errors import FacelightError

from .config import TrainConfig

__all__ = ["main", "run", "rtf_cosines", "plot_rtf_maps", "yale_summary", "deep_update"]

TARGETS = {"mean_deg": 12.0, "median_deg": 9.0, "share_over_75": 0.02}


def deep_update(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in recursively (a new dict; ``over``'s leaves win)."""
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_update(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def yale_summary(res: dict) -> dict:
    """The headline fields of an :func:`~facelight_torch.evaluate.evaluate_yale` result."""
    keys = ("n_images", "n_flagged", "n_evaluated", "mean_deg", "median_deg", "std_deg", "share_over_75",
            "azimuth_mae_deg", "elevation_mae_deg")
    out = {k: res.get(k) for k in keys}
    out["by_abs_azimuth"] = {k: {"n": b["n"], "mean_deg": b["mean_deg"], "median_deg": b["median_deg"]}
                             for k, b in res["by_abs_azimuth"].items()}
    return out


def _log(msg: str) -> None:
    print(f"[sim2real {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


class Runner:
    """Shared state of one report run: folders, the Yale evaluation, cached results."""

    def __init__(self, out: Path, runs: Path, workers: int, fresh: bool, yale_dir: Path) -> None:
        self.out = ensure_writable_dir(out)
        self.fig = ensure_writable_dir(out / "figures")
        self.runs = ensure_writable_dir(runs)
        self.workers = workers
        self.fresh = fresh
        self.yale_dir = yale_dir

    def train(self, cfg: TrainConfig, name: str) -> tuple[Path, dict]:
        """``facelight train`` into ``runs/NAME`` (reused when its metadata exists, unless ``--fresh``)."""
        from .cli import train

        folder = self.runs / name
        meta = folder / "metadata.json"
        if meta.is_file() and (folder / "model.npz").is_file() and not self.fresh:
            info = json.loads(meta.read_text())
            if info.get("config") == json.loads(json.dumps(to_dict(cfg))):
                _log(f"reusing {folder}")
                return folder / "model.npz", info
        _log(f"training {name}")
        info = train(cfg, folder, progress=False)
        return folder / "model.npz", info

    def evaluate(self, model_or_path: Any, name: str) -> dict:
        """Yale B (all subjects, per-subject median landmarks) of a model; the JSON goes to ``runs/yale-NAME.json``."""
        from facelight_torch.evaluate import evaluate_yale, load_any_model

        model = load_any_model(model_or_path) if isinstance(model_or_path, (str, Path)) else model_or_path
        res = evaluate_yale(model, self.yale_dir, progress=False, warn=lambda m: None)
        write_json(self.runs / f"yale-{name}.json", {k: v for k, v in res.items() if k != "per_image"})
        s = yale_summary(res)
        _log(f"{name}: Yale B mean {s['mean_deg']:.2f} median {s['median_deg']:.2f} "
             f"over75 {100 * s['share_over_75']:.2f} % flagged {s['n_flagged']}")
        s["_full"] = res
        return s


# ---------------------------------------------------------------------------------------------------------------
# RTF comparison


def refit_at(positions, cfg: TrainConfig, degree: int) -> np.ndarray:
    """RTFs (J, K) fitted on ``cfg``'s data at given positions (no selection), with ``cfg``'s normalisation."""
    from facelight_torch.rtf import fit_rtf

    from .cli import load_training_data
    from .fit import normalised

    _, observations, _, _ = load_training_data(cfg, progress=False)
    obs = observations(positions)
    In, ok = normalised(obs, cfg.fit.black_level)
    K = (degree + 1) ** 2
    return fit_rtf(In[ok], obs.lights[ok][:, :K], ridge=cfg.fit.ridge).numpy()


def rtf_cosines(A: np.ndarray, B: np.ndarray) -> dict[str, np.ndarray]:
    """Per-position cosine between two RTF matrices (J, K): all coefficients and bands 0-1, 0-2 only."""
    out = {}
    K = min(A.shape[1], B.shape[1])
    for name, k in (("all", K), ("bands01", 4), ("bands02", 9)):
        k = min(k, K)
        a, b = A[:, :k], B[:, :k]
        out[name] = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return out


def _sh_label(k: int) -> str:
    l = int(math.isqrt(k))
    return f"l={l}, m={k - l * (l + 1)}"


def plot_rtf_maps(uv: np.ndarray, rows: list[tuple[str, np.ndarray]], path: Path, num_coeffs: int = 9) -> None:
    """Each SH coefficient of each position's RTF as a dot at the position's canonical (eye-frame) location.

    Every model's T is scaled by the median of its band-0 column, so that the rows share one colour scale per
    coefficient (the paper's Figure 1(d)).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(num_coeffs, min(T.shape[1] for _, T in rows))
    Ts = [(name, T / max(float(np.median(T[:, 0])), 1e-12)) for name, T in rows]
    fig, axes = plt.subplots(len(rows), n, figsize=(1.55 * n, 1.9 * len(rows) + 0.4), squeeze=False)
    for k in range(n):
        lim = max(float(np.percentile(np.abs(T[:, k]), 98)) for _, T in Ts) or 1.0
        for r, (name, T) in enumerate(Ts):
            ax = axes[r, k]
            ax.scatter(uv[:, 0], uv[:, 1], c=T[:, k], s=4, cmap="RdBu_r", vmin=-lim, vmax=lim, linewidths=0)
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(1.75, -0.55)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(_sh_label(k), fontsize=8)
            if k == 0:
                ax.set_ylabel(name, fontsize=8)
    fig.suptitle("RTF maps: coefficient value per position (blue < 0 < red), same scale per column", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)


def plot_cosine_map(uv: np.ndarray, cos: dict[str, np.ndarray], path: Path) -> None:
    """Per-position cosine between synthetic and real RTFs: maps for three coefficient sets and a histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("bands01", "bands 0-1"), ("bands02", "bands 0-2"), ("all", "bands 0-4")]
    fig, axes = plt.subplots(1, 4, figsize=(10, 2.9))
    for ax, (k, label) in zip(axes[:3], keys):
        sc = ax.scatter(uv[:, 0], uv[:, 1], c=cos[k], s=6, cmap="viridis", vmin=0.5, vmax=1.0, linewidths=0)
        ax.set_xlim(-1.0, 1.0)
        ax.set_ylim(1.75, -0.55)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{label}: median {np.median(cos[k]):.3f}", fontsize=8)
    fig.colorbar(sc, ax=axes[:3], fraction=0.02)
    for k, label in keys:
        axes[3].hist(np.clip(cos[k], -1, 1), bins=40, range=(0, 1), histtype="step", label=label)
    axes[3].set_xlabel("cosine(synthetic, real)")
    axes[3].legend(fontsize=7, loc="upper left")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)


def plot_ablations(rows: list[dict], path: Path) -> None:
    """Yale B mean and median error per ablation (bars), baseline dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["name"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.75 * len(rows) + 1.5), 3.2))
    ax.bar(x - 0.2, [r["mean_deg"] for r in rows], 0.4, label="mean")
    ax.bar(x + 0.2, [r["median_deg"] for r in rows], 0.4, label="median")
    base = next((r for r in rows if r["name"] == "baseline"), None)
    if base:
        ax.axhline(base["mean_deg"], color="C0", ls="--", lw=0.8)
        ax.axhline(base["median_deg"], color="C1", ls="--", lw=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("Yale B error (deg)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------------
# held-out renders


def heldout_renders(model_path: Path, folder: Path, landmarks: str = "detected") -> dict:
    """Angle error of a model on renders it did not see: single-light renders, dominant-direction truth."""
    from facelight_torch.model import FaceLightModel, image_to_float
    from facelight_torch.sh import optimal_linear_direction
    from facelight_torch.synthetic import load_dataset

    from .fit import angle_deg

    import torch

    m = FaceLightModel.load(model_path)
    d = load_dataset(folder)
    lm = d["landmarks"] if landmarks == "detected" else d["landmarks_proj"]
    single = d["light_intensity"][:, 1] == 0
    sh = d["sh"].astype(np.float64)
    lum = 0.2126 * sh[:, 0] + 0.7152 * sh[:, 1] + 0.0722 * sh[:, 2]
    truth = optimal_linear_direction(torch.from_numpy(lum)).numpy()
    angles, flagged = [], 0
    for i in np.flatnonzero(single):
        if not np.isfinite(lm[i]).all():
            flagged += 1
            continue
        # renders are gamma-encoded: linearise with the image's own gamma (the model runs on linear images)
        img = image_to_float(np.ascontiguousarray(d["images"][i, :, :, 1]), float(d["gamma"][i]))
        r = m.estimator.estimate(m.sample(img, lm[i]))
        if not r.usable:
            flagged += 1
            continue
        angles.append(float(angle_deg(r.direction, truth[i])))
    a = np.array(angles)
    return {"n": int(len(a)), "flagged": flagged, "mean_deg": float(a.mean()) if len(a) else None,
            "median_deg": float(np.median(a)) if len(a) else None}


# ---------------------------------------------------------------------------------------------------------------
# the run


def _render(rcfg_dict: dict, folder: Path, workers: int) -> Path:
    from facelight_torch.synthetic import SyntheticConfig, render_dataset

    rcfg = from_dict(SyntheticConfig, rcfg_dict)
    m = folder / "manifest.json"
    if m.is_file():
        try:
            done = json.loads(m.read_text())
            if done.get("complete") and done.get("config") == json.loads(json.dumps(to_dict(rcfg))):
                _log(f"reusing renders {folder}")
                return folder
        except (OSError, ValueError):
            pass
    _log(f"rendering {rcfg.num_images} faces into {folder}")
    t0 = time.time()
    render_dataset(rcfg, folder, workers=workers, progress=False)
    _log(f"rendered {folder} in {time.time() - t0:.0f} s")
    return folder


def _row(name: str, s: dict, extra: dict | None = None) -> dict:
    r = {"name": name, "mean_deg": s["mean_deg"], "median_deg": s["median_deg"], "share_over_75": s["share_over_75"],
         "n_evaluated": s["n_evaluated"], "n_flagged": s["n_flagged"],
         "by_abs_azimuth": {k: b["mean_deg"] for k, b in s["by_abs_azimuth"].items()}}
    r.update(extra or {})
    return r


def run(args: argparse.Namespace) -> dict:
    """Everything in the module docstring; returns the report dict (also written as ``sim2real.json``)."""
    from facelight_torch.model import FaceLightModel

    t_start = time.time()
    R = Runner(Path(args.out), Path(args.runs), args.workers, args.fresh,
               Path(args.yale_dir) if args.yale_dir else shared_dir() / "data" / "CroppedYale")
    report: dict[str, Any] = {"command": " ".join(["python -m facelight_torch.train.sim2real"] + sys.argv[1:]),
                              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    syn_cfg = load_config(TrainConfig, args.config)
    yale_cfg = load_config(TrainConfig, args.real_config)

    # 1. synthetic-only
    syn_path, syn_info = R.train(syn_cfg, "synthetic-only")
    syn = R.evaluate(syn_path, "synthetic-only")
    from facelight_torch.evaluate import plot_figure6

    plot_figure6(syn["_full"], R.fig / "fig6_synthetic_only.png")
    if args.ship:
        shutil.copyfile(syn_path, args.ship)
        _log(f"copied {syn_path} to {args.ship}")
    report["synthetic_only"] = {**{k: v for k, v in syn.items() if k != "_full"}, "train": syn_info.get("data"),
                                "config": args.config, "J": syn_info.get("num_points"),
                                "L": syn_info.get("sh_degree"), "train_seconds": syn_info.get("seconds")}

    # 2. real faces, subject-disjoint 4-fold CV
    real_path, real_info = R.train(yale_cfg, "yale")
    report["real_cv"] = {**real_info.get("cv", {}), "folds": yale_cfg.cv.folds, "config": args.real_config}
    _log(f"real CV: {report['real_cv']}")

    # 3. training and estimator variants on the same renders
    variants = []
    variants.append(_row(f"synthetic-only ({syn_cfg.data.synthetic_landmarks} landmarks)", syn))
    for lm_mode in ("detected", "projected", "debiased"):
        if lm_mode == syn_cfg.data.synthetic_landmarks:
            continue
        c = replace(syn_cfg, data=replace(syn_cfg.data, synthetic_landmarks=lm_mode))
        p, _ = R.train(c, f"var-landmarks-{lm_mode}")
        variants.append(_row(f"{lm_mode} landmarks", R.evaluate(p, f"var-landmarks-{lm_mode}")))
    c = replace(syn_cfg, data=replace(syn_cfg.data, linearise=False))
    p, _ = R.train(c, "var-no-linearise")
    variants.append(_row("no gamma linearisation of the renders", R.evaluate(p, "var-no-linearise")))
    for deg in (2,):
        c = replace(syn_cfg, fit=replace(syn_cfg.fit, degree=deg))
        p, _ = R.train(c, f"var-degree{deg}")
        variants.append(_row(f"SH degree {deg} RTFs", R.evaluate(p, f"var-degree{deg}")))
    c = replace(syn_cfg, positions=replace(syn_cfg.positions, num_points=300))
    p, _ = R.train(c, "var-j300")
    variants.append(_row("J = 300 positions", R.evaluate(p, "var-j300")))
    syn_model = FaceLightModel.load(syn_path)
    for solver in ("ls", "ridge", "double", "auto"):
        variants.append(_row(f"solver {solver}", R.evaluate(syn_model.with_settings(solver=solver), f"solver-{solver}")))
    variants.append(_row("solver single, robust", R.evaluate(syn_model.with_settings(robust=True), "solver-robust")))
    report["variants"] = variants

    # 4. ablations
    spec = yaml.safe_load(Path(args.ablations).read_text())
    try:
        base_render = deep_update(yaml.safe_load(Path(spec["render_base"]).read_text()) or {}, spec.get("render") or {})
        ablations = spec["ablations"]
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{args.ablations}: needs render_base, render and ablations ({e})") from None
    base_train = deep_update(to_dict(syn_cfg), spec.get("train") or {})
    rows = []
    heldout = None
    for name, over in (ablations or {}).items():
        over = over or {}
        rdict = deep_update(base_render, over.get("render") or {})
        folder = _render(rdict, R.runs / f"abl-{name}", R.workers)
        tdict = deep_update(base_train, over.get("train") or {})
        tdict["data"]["synthetic_dir"] = str(folder)
        tdict["data"]["render_config"] = None
        tdict["name"] = f"ablation-{name}"
        tcfg = from_dict(TrainConfig, tdict)
        p, info = R.train(tcfg, f"abl-{name}-model")
        s = R.evaluate(p, f"abl-{name}")
        rows.append(_row(name, s, {"description": over.get("description", ""), "images": info["data"]["images"],
                                   "identities": info["data"]["identities"]}))
        if name == "baseline":
            heldout = heldout_renders(syn_path, folder)
            _log(f"synthetic-only on held-out baseline renders: {heldout}")
    report["ablations"] = rows
    report["heldout_renders"] = heldout
    if rows:
        plot_ablations(rows, R.fig / "ablations.png")

    # 5. RTF maps and cosine
    syn_model = FaceLightModel.load(syn_path)
    real_model = FaceLightModel.load(real_path)
    T_real_at_syn = refit_at(syn_model.positions, yale_cfg, syn_model.degree)
    cos = rtf_cosines(syn_model.T, T_real_at_syn)
    T_syn_at_real = refit_at(real_model.positions, syn_cfg, real_model.degree)
    cos_r = rtf_cosines(T_syn_at_real, real_model.T)
    report["rtf_cosine"] = {
        "at_synthetic_positions": {k: {"median": float(np.median(v)), "mean": float(v.mean()),
                                       "p10": float(np.percentile(v, 10))} for k, v in cos.items()},
        "at_real_positions": {k: {"median": float(np.median(v)), "mean": float(v.mean()),
                                  "p10": float(np.percentile(v, 10))} for k, v in cos_r.items()},
    }
    plot_rtf_maps(syn_model.positions.eye_uv,
                  [("real (Yale B, refit here)", T_real_at_syn), ("synthetic-only", syn_model.T)],
                  R.fig / "rtf_maps_synthetic_positions.png")
    plot_rtf_maps(real_model.positions.eye_uv,
                  [("real (configs/yale.yaml)", real_model.T), ("synthetic, refit here", T_syn_at_real)],
                  R.fig / "rtf_maps_real_positions.png")
    plot_cosine_map(syn_model.positions.eye_uv, cos, R.fig / "rtf_cosine.png")
    report["seconds"] = round(time.time() - t_start, 1)
    write_json(R.out / "sim2real.json", report)
    write_report(report, R.out / "sim2real.md")
    _log(f"wrote {R.out / 'sim2real.md'} and {R.out / 'sim2real.json'} in {report['seconds']:.0f} s")
    return report


# ---------------------------------------------------------------------------------------------------------------
# markdown


def _f(v: Any, pct: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.2f} %" if pct else f"{v:.2f}"


def _table(rows: list[dict], first: str = "variant") -> list[str]:
    bins = list(rows[0]["by_abs_azimuth"]) if rows else []
    head = f"| {first} | mean | median | > 75 deg | " + " | ".join(f"abs az {b}" for b in bins) + " | n (flagged) |"
    out = [head, "|" + "---|" * (5 + len(bins))]
    for r in rows:
        out.append(f"| {r['name']} | {_f(r['mean_deg'])} | {_f(r['median_deg'])} | {_f(r['share_over_75'], True)} | "
                   + " | ".join(_f(r["by_abs_azimuth"][b]) for b in bins) + f" | {r['n_evaluated']} ({r['n_flagged']}) |")
    return out


def write_report(rep: dict, path: Path) -> None:
    """``reports/sim2real.md`` from the report dict (numbers only from this run; the prose is in NOTES below)."""
    s, c = rep["synthetic_only"], rep["real_cv"]
    ok = {k: (s[k] is not None and s[k] <= v) for k, v in TARGETS.items()}
    L = [
        "# Sim-to-real: a light estimator fitted on renders only, tested on real faces",
        "",
        f"Generated by `{rep['command']}` ({rep['seconds'] / 60:.0f} min, started {rep['started']}). Every number "
        "and figure below comes from that run; renders and intermediate models are in `runs/sim2real/` (not committed).",
        "",
        "## Headline: Yale B (28 subjects, 64 single-light images each)",
        "",
        "| model | trained on | mean | median | > 75 deg | evaluated (flagged) |",
        "|---|---|---|---|---|---|",
        f"| `models/synthetic-only.npz` ({s['config']}) | {s['train']['images']} renders of "
        f"{s['train']['identities']} synthetic identities, no real face | {_f(s['mean_deg'])} | "
        f"{_f(s['median_deg'])} | {_f(s['share_over_75'], True)} | {s['n_evaluated']} ({s['n_flagged']}) |",
        f"| real faces ({c['config']}), {c['folds']}-fold subject-disjoint CV | 21 Yale subjects per fold | "
        f"{_f(c.get('mean_deg'))} | {_f(c.get('median_deg'))} | {_f(c.get('share_over_75'), True)} | "
        f"{c.get('n_evaluated')} ({c.get('n_flagged')}) |",
        "",
        "Targets for synthetic-only: mean <= 12 deg ({}), median <= 9 deg ({}), share over 75 deg <= 2 % ({}).".format(
            *("met" if ok[k] else "**missed**" for k in ("mean_deg", "median_deg", "share_over_75"))),
        "",
        "Error by |azimuth| of the true light (synthetic-only): " + ", ".join(
            f"{k} deg: {_f(b['mean_deg'])} mean / {_f(b['median_deg'])} median (n={b['n']})"
            for k, b in s["by_abs_azimuth"].items()) + ".",
        "",
        "![Figure 6: estimated vs true azimuth and elevation of the synthetic-only model](figures/fig6_synthetic_only.png)",
        "",
    ]
    h = rep.get("heldout_renders")
    if h:
        L += [f"Sim-to-sim for comparison: the synthetic-only model on {h['n']} held-out single-light renders of new "
              f"identities (the ablation baseline set): mean {_f(h['mean_deg'])}, median {_f(h['median_deg'])} deg "
              f"({h['flagged']} flagged).", ""]
    L += ["## Training choices and estimator solvers (same renders, re-fitted; Yale B all subjects)", ""]
    L += _table(rep["variants"])
    L += ["", "## Ablations: one render switch changed, smaller sets, re-rendered and re-fitted", ""]
    if rep["ablations"]:
        a0 = rep["ablations"][0]
        L += [f"Each set has {a0['images']} renders (same seed, so the sets differ only by the switch, except where "
              "the switch changes the random draws); trained with the synthetic-only settings; the baseline row is "
              "the same-size set with the default switches. Spec: `configs/synthetic-ablations.yaml`.", ""]
        rows = [dict(r, name=f"{r['name']}" + (f" ({r['description']})" if r.get("description") else ""))
                for r in rep["ablations"]]
        L += _table(rows, "ablation")
        L += ["", "![Yale B error per ablation](figures/ablations.png)", ""]
    rc = rep["rtf_cosine"]
    L += ["## RTFs: synthetic vs real", "",
          "Per-position cosine between the synthetic-only model's RTFs and real RTFs fitted on all 28 Yale B "
          "subjects at the same positions (and, the other way round, synthetic RTFs re-fitted at the real model's "
          "positions):", "",
          "| positions | coefficients | median cos | mean cos | 10th pct |", "|---|---|---|---|---|"]
    for where, lab in (("at_synthetic_positions", "synthetic model's J"), ("at_real_positions", "real model's J")):
        for k, kl in (("bands01", "bands 0-1"), ("bands02", "bands 0-2"), ("all", "bands 0-4")):
            v = rc[where][k]
            L.append(f"| {lab} | {kl} | {v['median']:.3f} | {v['mean']:.3f} | {v['p10']:.3f} |")
    L += ["", "![RTF maps at the synthetic model's positions](figures/rtf_maps_synthetic_positions.png)", "",
          "![RTF maps at the real model's positions](figures/rtf_maps_real_positions.png)", "",
          "![Per-position cosine](figures/rtf_cosine.png)", ""]
    notes = Path(__file__).with_name("sim2real_notes.md")
    if notes.is_file():
        L += [notes.read_text().strip(), ""]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(L) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facelight_torch.train.sim2real", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="reports", help="report folder (sim2real.md, sim2real.json, figures/)")
    p.add_argument("--runs", default="runs/sim2real", help="renders and models (git-ignored)")
    p.add_argument("--config", default="configs/synthetic-only.yaml")
    p.add_argument("--real-config", default="configs/yale.yaml")
    p.add_argument("--ablations", default="configs/synthetic-ablations.yaml")
    p.add_argument("--yale-dir", default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ship", default=None, help="copy the synthetic-only model here (e.g. models/synthetic-only.npz)")
    p.add_argument("--fresh", action="store_true", help="re-train even when a run folder holds the same config")
    args = p.parse_args(argv)
    try:
        run(args)
    except (FacelightError, ConfigError) as e:
        print(f"sim2real: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
