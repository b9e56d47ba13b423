"""The Yale B loader copes with missing, black, truncated, empty, wrong-size and unlabelled files."""
import shutil
from pathlib import Path

import numpy as np
import pytest

from facelight_torch.errors import InputError
from facelight_torch.yale import load_yale, read_grey, yale_direction


def write_pgm(path: Path, img: np.ndarray) -> None:
    h, w = img.shape
    path.write_bytes(b"P5\n%d %d\n255\n" % (w, h) + img.astype(np.uint8).tobytes())


@pytest.fixture
def fake_yale(tmp_path):
    root = tmp_path / "CroppedYale"
    s = root / "yaleB01"
    s.mkdir(parents=True)
    rng = np.random.default_rng(0)
    write_pgm(s / "yaleB01_P00A+000E+00.pgm", rng.integers(0, 255, (192, 168)))
    write_pgm(s / "yaleB01_P00A+050E-20.pgm", rng.integers(0, 255, (192, 168)))
    write_pgm(s / "yaleB01_P00A-110E+65.pgm", np.zeros((192, 168)))  # black: loaded, flagged later
    full = b"P5\n168 192\n255\n" + bytes(168 * 192)
    (s / "yaleB01_P00A+095E+00.pgm").write_bytes(full[: len(full) // 2])  # truncated
    (s / "yaleB01_P00A+120E+00.pgm").write_bytes(b"")  # empty
    write_pgm(s / "yaleB01_P00A+130E+20.pgm", np.zeros((480, 640)))  # wrong size
    write_pgm(s / "yaleB01_P00_Ambient.pgm", np.zeros((480, 640)))  # unlabelled
    (s / "yaleB01_P00.info").write_text("list\n")
    (root / "notasubject").mkdir()
    return root


def test_loader_copes_with_bad_files(fake_yale):
    ds = load_yale(fake_yale)
    names = sorted(im.path.name for im in ds.images)
    assert names == ["yaleB01_P00A+000E+00.pgm", "yaleB01_P00A+050E-20.pgm", "yaleB01_P00A-110E+65.pgm"]
    reasons = {p.name: r for p, r in ds.skipped}
    assert "truncated" in reasons["yaleB01_P00A+095E+00.pgm"]
    assert "empty" in reasons["yaleB01_P00A+120E+00.pgm"]
    assert "expected 168x192" in reasons["yaleB01_P00A+130E+20.pgm"]
    assert all(str(fake_yale) in r for r in reasons.values())  # each reason names the file
    assert ds.n_found == 6
    assert [p.name for p in ds.ignored] == ["yaleB01_P00_Ambient.pgm"]
    im = next(i for i in ds.images if i.azimuth == 50)
    assert im.elevation == -20
    np.testing.assert_allclose(im.direction, yale_direction(50, -20))


def test_loader_errors(tmp_path, fake_yale):
    with pytest.raises(InputError, match="not found"):
        load_yale(tmp_path / "nope")
    with pytest.raises(InputError, match="yaleB02"):
        load_yale(fake_yale, ["yaleB02"])
    with pytest.raises(InputError, match="look like"):
        load_yale(fake_yale, ["bob"])
    empty = tmp_path / "empty" / "yaleB03"
    empty.mkdir(parents=True)
    with pytest.raises(InputError, match="no usable"):
        load_yale(empty.parent)


def test_read_grey_names_the_file(tmp_path):
    f = tmp_path / "x.png"
    f.write_bytes(b"garbage")
    with pytest.raises(InputError, match="x.png"):
        read_grey(f)


def test_real_yale_subject(yale_dir):
    ds = load_yale(yale_dir, ["yaleB01"])
    assert len(ds.images) >= 60
    assert all(im.image.shape == (192, 168) for im in ds.images)


def test_subject_landmarks_names_a_count_mismatch(fake_yale):
    from facelight_torch.yale import subject_landmarks

    ds = load_yale(fake_yale)
    n = len(ds.images)
    with pytest.raises(InputError, match=rf"\(N, 468, C\) with N = {n} images, got \({n + 1}, 468, 3\)"):
        subject_landmarks(ds, np.zeros((n + 1, 468, 3)))
