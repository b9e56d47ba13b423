"""The on-disk format of a rendered face data set: shard files, the manifest, and reading them back.

Dataset layout (``facelight render-faces --config C --out DIR``)::

    DIR/manifest.json      format, version, config, seed, num_images, shard_size, complete,
                           shards: [{file, index, first, count, sha256, seconds}]
    DIR/shard_00000.npz    one shard (np.load-able zip, fixed timestamps, so byte-identical for a seed)

Arrays of a shard (N images):

==================  ===================  ==========================================================================
``images``          uint8 (N, H, W, 3)   BGR; grey mode: 3 equal channels
``sh``              float32 (N, 3, 25)   RGB rows of the light's SH radiance, degree 4, camera frame, in linear
                                         camera units (exposure and white balance applied): a white Lambertian
                                         surface with normal n has linear value ``sum_lm A_l sh_lm Y_lm(n) / pi``
                                         before the response curve. Delta lights are ``intensity * Y(w)``, the
                                         environment's own SH (bands 0-2) is added.
``env_sh``          float32 (N, 3, 25)   the environment's part of ``sh``
``landmarks``       float32 (N, 468, 2)  FaceMesh landmarks detected on the image (x, y px; NaN when not found)
``landmarks_proj``  float32 (N, 468, 2)  the same 468 points projected from the mesh (correspondence in
                                         ``facelight_torch/data/sfm_facemesh.npz``)
``mask``            uint8 (N, H, W)      1 where the face mesh covers the pixel (coverage >= 0.5) and no occluder
                                         (hair, hand, microphone) does (coverage < 0.5)
``identity``        int32 (N,)           identity index (``index // images_per_identity``)
``albedo``          float32 (N,)         the identity's mean face albedo (linear luminance, face oval)
``rotation``        float32 (N, 3, 3)    head -> camera rotation of the SFM mesh (SFM frame)
``light_dirs``      float32 (N, 3, 3)    up to 3 unit directions towards the lights (zero rows unused)
``light_intensity`` float32 (N, 3)       their intensities (luminance, camera units; 0 unused)
``light_rgb``       float32 (N, 3, 3)    their RGB radiance factors (intensity x colour)
``exposure``        float32 (N,)         linear gain applied (scene units -> camera units)
``gamma``           float32 (N,)         the response ``display = linear ** (1 / gamma)``
``expression``      float32 (N, 6)       blendshape weights
``pose``            float32 (N, 3)       yaw, pitch, roll in degrees as drawn (in ``face.pose_frame``)
``index``           int64 (N,)           global image index
==================  ===================  ==========================================================================

Pixel coordinates: x to the right, y down, (0, 0) is the top-left corner of the top-left pixel (as FaceMesh).
Camera frame: x = image right, y = up, z = toward the camera; light direction = direction toward the light.

Example:
    $ facelight render-faces --config configs/synthetic-small.yaml --out /tmp/faces --workers 2
    >>> data = load_dataset(tmp / "faces")     # images (N, 192, 168, 3), sh (N, 3, 25), ...; here no dataset:
    Traceback (most recent call last):
    ...
    facelight_torch.errors.InputError: ...faces/manifest.json: not found; ... is not a render-faces output folder
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import zipfile
from pathlib import Path
from collections.abc import Iterator, Sequence
from typing import Any, BinaryIO

import numpy as np

from facelight_torch.config import to_dict
from facelight_torch.errors import InputError
from facelight_torch.synth.config import SyntheticConfig

__all__ = ["FORMAT", "VERSION", "SHARD_ARRAYS", "REQUIRED_ARRAYS", "shard_name", "write_npz_deterministic",
           "sha256_file", "plan_shards", "manifest_base", "read_manifest", "diff_keys", "dataset_shards", "read_shard",
           "iter_dataset", "load_dataset", "ShardImages", "replicate_dataset"]

FORMAT = "facelight-synthetic-faces"
VERSION = 1

SHARD_ARRAYS: dict[str, str] = {  # per-image key -> shard array name
    "image": "images", "sh": "sh", "env_sh": "env_sh", "landmarks": "landmarks", "landmarks_proj": "landmarks_proj",
    "mask": "mask", "identity": "identity", "albedo": "albedo", "rotation": "rotation", "light_dirs": "light_dirs",
    "light_intensity": "light_intensity", "light_rgb": "light_rgb", "exposure": "exposure", "gamma": "gamma",
    "expression": "expression", "pose": "pose", "index": "index",
}
REQUIRED_ARRAYS = ("images", "sh", "landmarks", "landmarks_proj", "mask", "identity", "albedo", "rotation",
                   "light_dirs", "light_intensity")


def shard_name(i: int) -> str:
    """File name of shard ``i``: ``shard_00000.npz``."""
    return f"shard_{i:05d}.npz"


def write_npz_deterministic(path: str | os.PathLike | BinaryIO, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """``np.savez`` with fixed zip timestamps and sorted members, so equal arrays give equal bytes (to a path or a
    seekable binary file). ``arrays``: name -> array of any shape and dtype."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method, allowZip64=True) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            if compress:  # fast deflate level (the field is private: _compresslevel <= 3.12, compress_level 3.13)
                for attr in ("compress_level", "_compresslevel"):
                    with contextlib.suppress(AttributeError):
                        setattr(info, attr, 1)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arrays[name]), allow_pickle=False)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def plan_shards(total: int, shard_size: int) -> list[tuple[int, int, int]]:
    """The shards of ``total`` images: ``(shard index, first image, count)`` each.

    Example:
        >>> plan_shards(5, 2)
        [(0, 0, 2), (1, 2, 2), (2, 4, 1)]
    """
    return [(s, f, min(shard_size, total - f)) for s, f in enumerate(range(0, total, shard_size))]


def manifest_base(cfg: SyntheticConfig, total: int) -> dict[str, Any]:
    """A fresh manifest (no shard done) of a data set of ``total`` images rendered with ``cfg``."""
    return {"format": FORMAT, "version": VERSION, "seed": cfg.seed, "num_images": total,
            "shard_size": cfg.shard_size, "config": json.loads(json.dumps(to_dict(cfg))), "complete": False,
            "shards": []}


def read_manifest(path: Path) -> dict[str, Any]:
    """Read and check a ``manifest.json`` (format and version); InputError naming the file otherwise."""
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable manifest ({e}); delete the folder's manifest.json to start over") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise InputError(f"{path}: not a render-faces manifest (format {m.get('format') if isinstance(m, dict) else None!r})")
    if m.get("version") != VERSION:
        raise InputError(f"{path}: dataset version {m.get('version')} but this code writes version {VERSION}")
    return m


def diff_keys(a: Any, b: Any, where: str = "") -> list[str]:
    """Dotted paths of the keys whose values differ between two nested dicts (``["face.yaw_deg"]``)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += diff_keys(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
        return out
    return [] if a == b else [where]



def dataset_shards(path: str | os.PathLike, allow_incomplete: bool = False) -> tuple[dict[str, Any], list[dict]]:
    """The manifest of a rendered data set and its finished shards' entries in index order.

    Raises:
        InputError: missing/unreadable manifest, an unfinished data set (unless ``allow_incomplete``), no shards.

    Example:
        >>> dataset_shards(tmp / "faces")       # a render-faces folder -> (manifest, shards); not one here:
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...manifest.json: not found; ...
    """
    folder = Path(path)
    mpath = folder / "manifest.json"
    if not mpath.is_file():
        raise InputError(f"{mpath}: not found; {folder} is not a render-faces output folder")
    m = read_manifest(mpath)
    if not m.get("complete") and not allow_incomplete:
        raise InputError(f"{mpath}: the dataset is incomplete ({len(m.get('shards', []))} shards done); "
                         f"resume with: facelight render-faces --config ... --out {folder}")
    shards = sorted(m.get("shards", []), key=lambda s: int(s["index"]))
    if not shards:
        raise InputError(f"{mpath}: no finished shards")
    return m, shards


def read_shard(folder: str | os.PathLike, entry: dict, names: tuple[str, ...] | list[str] | None = None,
               verify: bool = True, exclude: tuple[str, ...] | list[str] = ()) -> dict[str, np.ndarray]:
    """The arrays ``names`` (None: all but ``exclude``) of one shard of a manifest, checked against its entry:
    name -> array (n, ...), n = the shard's image count.

    Only the named members are decompressed, so reading the small arrays of a shard skips its images.

    Raises:
        InputError: the shard is missing, corrupt (sha256), unreadable, lacks a required or named array, or an
            array's length differs from the manifest's count; the message names the file.
    """
    folder = Path(folder)
    p = folder / str(entry["file"])
    if not p.is_file():
        raise InputError(f"{p}: shard listed in the manifest is missing; re-run render-faces with --out {folder}")
    if verify and sha256_file(p) != entry.get("sha256"):
        raise InputError(f"{p}: corrupt shard (sha256 differs from the manifest); delete it and re-run "
                         f"render-faces with --out {folder} to re-render it")
    try:
        with np.load(p, allow_pickle=False) as z:
            want = REQUIRED_ARRAYS if names is None else names
            missing = [k for k in want if k not in z.files and k not in exclude]
            if missing:
                raise InputError(f"{p}: shard lacks arrays {missing}")
            arrays = {k: z[k] for k in (z.files if names is None else names) if k not in exclude}
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{p}: unreadable shard ({e}); delete it and re-run render-faces") from None
    for k, a in arrays.items():
        if len(a) != int(entry["count"]):
            raise InputError(f"{p}: array {k} has {len(a)} rows, the manifest says {entry['count']}")
    return arrays


def iter_dataset(path: str | os.PathLike, names: tuple[str, ...] | list[str] | None = None, verify: bool = True,
                 allow_incomplete: bool = False,
                 exclude: tuple[str, ...] | list[str] = ()) -> Iterator[tuple[dict, dict[str, np.ndarray]]]:
    """Stream a rendered data set shard by shard: ``(manifest entry, arrays)`` in index order, one shard in memory.

    Example (a render-faces folder streams ``(entry, arrays)``; not one here):
        >>> next(iter_dataset(tmp / "no-faces", names=["images", "gamma"]))
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...manifest.json: not found; ...
    """
    _, shards = dataset_shards(path, allow_incomplete)
    for e in shards:
        yield e, read_shard(path, e, names, verify, exclude)


def load_dataset(path: str | os.PathLike, verify: bool = True, allow_incomplete: bool = False,
                 names: tuple[str, ...] | list[str] | None = None,
                 exclude: tuple[str, ...] | list[str] = ()) -> dict[str, np.ndarray]:
    """Load a rendered dataset: every shard's arrays (or only ``names``) concatenated in index order, name ->
    array (N, ...) over all N images (e.g. ``images`` (N, H, W, 3) uint8, ``landmarks`` (N, 468, 3)).

    Args:
        path: the folder written by ``facelight render-faces``.
        verify: check every shard's sha256 against the manifest.
        allow_incomplete: load the finished shards of an unfinished render instead of raising.
        names: load only these arrays (None: all).
        exclude: skip these arrays (``("images", "mask")`` keeps memory small; :class:`ShardImages` streams the
            images).

    Raises:
        InputError: missing/unreadable manifest, a missing, corrupt or mismatching shard (named), or an
            unfinished dataset.

    Example:
        >>> load_dataset(tmp / "no-faces")      # a render-faces folder -> dict of arrays; not one here:
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...manifest.json: not found; ...
    """
    parts: dict[str, list[np.ndarray]] = {}
    for _, arrays in iter_dataset(path, names, verify, allow_incomplete, exclude):
        for k, a in arrays.items():
            parts.setdefault(k, []).append(a)
    return {k: np.concatenate(v) for k, v in parts.items()}


class ShardImages(Sequence):
    """The images of a rendered data set as a read-only sequence that holds one shard in memory at a time.

    ``images[i]`` decompresses image ``i``'s shard on first access (and drops the previous one), so reading in
    index order costs one pass over the files and the memory of one shard, whatever the data set's size.

    Args:
        path: the data set folder.
        channel: keep only this channel (grey renders store 3 equal ones: ``channel=1``), or None for BGR.
        verify: check each shard's sha256 when it is read.
        allow_incomplete: use the finished shards of an unfinished render.
        array: ``"images"`` or ``"mask"`` (the visible-face masks (H, W) uint8).

    Example (on a render-faces folder ``len(imgs), imgs[0].shape`` is e.g. ``(512, (192, 168))``; not one here):
        >>> imgs = ShardImages(tmp / "no-faces", channel=1)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...manifest.json: not found; ...
    """

    def __init__(self, path: str | os.PathLike, channel: int | None = None, verify: bool = False,
                 allow_incomplete: bool = False, array: str = "images") -> None:
        if array not in ("images", "mask"):
            raise InputError(f"ShardImages reads 'images' or 'mask', got {array!r}")
        self.path = Path(path)
        self.channel, self.verify, self.array = channel, verify, array
        _, self.shards = dataset_shards(path, allow_incomplete)
        self._starts = np.cumsum([0] + [int(e["count"]) for e in self.shards])
        self._cur: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, i: int) -> np.ndarray:  # type: ignore[override]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"image {i} of {len(self)}")
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        if self._cur is None or self._cur[0] != k:
            self._cur = None  # free the previous shard before reading the next
            imgs = read_shard(self.path, self.shards[k], [self.array], self.verify)[self.array]
            self._cur = (k, np.ascontiguousarray(imgs[..., self.channel]) if self.channel is not None else imgs)
        return self._cur[1][i - int(self._starts[k])]


def replicate_dataset(src: str | os.PathLike, out: str | os.PathLike, shards: int) -> Path:
    """A data set of ``shards`` copies of ``src``'s first shard (symbolic links and a manifest), to measure what
    training costs per shard without rendering (the copies hold the same faces).

    Example:
        $ python -m facelight_torch.synth.shards --replicate runs/faces --shards 391 --out /tmp/faces-100k
    """
    m, entries = dataset_shards(src)
    first = entries[0]
    base = (Path(src) / str(first["file"])).resolve()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=False)
    count = int(first["count"])
    m = dict(m, num_images=shards * count, shard_size=count, complete=True, shards=[])
    for k in range(shards):
        (folder / shard_name(k)).symlink_to(base)
        m["shards"].append(dict(first, file=shard_name(k), index=k, first=k * count))
    (folder / "manifest.json").write_text(json.dumps(m))
    return folder


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m facelight_torch.synth.shards",
                                 description="a data set of N copies of a render-faces folder's first shard")
    ap.add_argument("--replicate", required=True, metavar="SRC", help="a render-faces output folder")
    ap.add_argument("--shards", type=int, required=True)
    ap.add_argument("--out", required=True, help="new folder")
    a = ap.parse_args()
    print(replicate_dataset(a.replicate, a.out, a.shards))
