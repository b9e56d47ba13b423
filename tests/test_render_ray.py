"""render-faces on Ray: a local two-CPU Ray gives the same shard bytes and manifest as the in-process path, also when
a worker dies mid-shard (Ray retries the task); without Ray, --ray says how to install it."""
from __future__ import annotations

import json
import os
import sys
from dataclasses import replace

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from facelight_torch.synth.config import SyntheticConfig  # noqa: E402
from facelight_torch.synth.driver import render_dataset  # noqa: E402
from facelight_torch.synth.ray_engine import INSTALL_HINT, KILL_DIR_ENV  # noqa: E402


def _cfg() -> SyntheticConfig:
    # small and cheap (no FaceMesh, no occlusion rays): the test is about the engine, not the renderer
    cfg = SyntheticConfig(seed=5, num_images=4, images_per_identity=2, shard_size=2, detect_landmarks=False)
    return replace(cfg, render=replace(cfg.render, ambient_occlusion=False))


def _entries(folder) -> list[tuple]:
    m = json.loads((folder / "manifest.json").read_text())
    assert m["complete"]
    return [(e["file"], e["index"], e["first"], e["count"], e["sha256"]) for e in m["shards"]]


def test_ray_matches_in_process_and_survives_a_killed_worker(sfm_dir, tmp_path, monkeypatch):
    pytest.importorskip("ray", reason='Ray is not installed (pip install "facelight[cluster]"; scripts/install does)')
    cfg = _cfg()
    ref = tmp_path / "ref"
    render_dataset(cfg, ref, workers=1, model_dir=sfm_dir, progress=False)
    kill = tmp_path / "kill"
    kill.mkdir()
    (kill / "kill_1").write_text("")  # the worker rendering shard 1 exits after its first image
    monkeypatch.setenv(KILL_DIR_ENV, str(kill))
    out = tmp_path / "ray"
    res = render_dataset(cfg, out, workers=2, model_dir=sfm_dir, progress=False, ray=True)
    assert res["engine"] == "ray" and res["slots"] == 2 and res["complete"]
    assert not (kill / "kill_1").exists(), "the fault hook never ran: the kill was not exercised"
    assert _entries(out) == _entries(ref)
    for name, *_ in _entries(ref):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    m_ref = json.loads((ref / "manifest.json").read_text())
    m_ray = json.loads((out / "manifest.json").read_text())
    for m in (m_ref, m_ray):
        for e in m["shards"]:
            e.pop("seconds")
    assert m_ray == m_ref


def test_ray_flag_without_ray_says_how_to_install(tmp_path, monkeypatch, capsys):
    from facelight_torch.cli import main as cli_main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    cfg = tmp_path / "c.yaml"
    cfg.write_text("num_images: 2\nshard_size: 1\n")
    rc = cli_main(["render-faces", "--config", str(cfg), "--out", str(tmp_path / "o"), "--ray"])
    err = capsys.readouterr().err
    assert rc == 2 and INSTALL_HINT in err and "facelight[cluster]" in err
    assert not (tmp_path / "o").exists()  # nothing written


@pytest.mark.parametrize("todo,slots,ipi", [([(0, 0, 256)], 2, 8), ([(3, 768, 256), (4, 1024, 100)], 2, 4),
                                            ([(0, 0, 5)], 8, 1), ([(s, 10 * s, 10) for s in range(6)], 2, 8),
                                            ([(0, 0, 3)], 1, 1)])
def test_pieces_cover_each_shard_once_and_feed_every_slot(todo, slots, ipi):
    from facelight_torch.synth.driver import plan_pieces

    pieces = plan_pieces(todo, slots, ipi)
    for s, f, c in todo:
        mine = sorted((p for p in pieces if p[0] == s), key=lambda p: p[1])
        covered = [i for _, a, n, _ in mine for i in range(a, a + n)]
        assert covered == list(range(f, f + c)), (s, mine)
        assert all(whole == (len(mine) == 1) for *_, whole in mine)
    if slots == 1 or len(todo) >= 2 * slots:
        assert pieces == [(s, f, c, True) for s, f, c in todo]  # nothing to gain from cutting shards
    else:
        assert len(pieces) >= min(2 * slots, sum(c for *_, c in todo))
