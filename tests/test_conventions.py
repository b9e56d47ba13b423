"""CONVENTIONS.md on real data: the axes of Yale B lights, images and estimates agree."""
import numpy as np

from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.face.sampling import sample_bilinear
from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks


def test_pixel_centres_are_integer_coordinates():
    img = np.arange(12, dtype=np.float32).reshape(3, 4)  # value = 4 y + x
    v = sample_bilinear(img, np.array([[0.0, 0.0], [3.0, 2.0], [1.5, 0.5]]))
    np.testing.assert_allclose(v, [0.0, 11.0, 3.5])
    assert np.isnan(sample_bilinear(img, np.array([[3.01, 0.0]]))[0])


def test_yale_light_on_subjects_right_is_image_left_and_minus_x(yale_dir):
    ds = load_yale(yale_dir, ["yaleB01"])
    by_name = {im.path.name: im for im in ds.images}
    left_lit = by_name["yaleB01_P00A+070E+00.pgm"]  # positive azimuth: the subject's right = image left
    img = left_lit.image.astype(float)
    assert img[:, :84].mean() > 1.5 * img[:, 84:].mean()
    assert left_lit.direction[0] < -0.9
    # the bundled model estimates a light from -x (image left), and from +y for a light above
    lm = subject_landmarks(ds, detect_landmarks(ds))
    model = FaceLightModel.load(default_model_path())
    i = ds.images.index(left_lit)
    r = model.estimate_image(left_lit.image, lm[i])
    assert r.usable and r.direction[0] < -0.8
    above = by_name["yaleB01_P00A+000E+45.pgm"]
    r = model.estimate_image(above.image, lm[ds.images.index(above)])
    assert r.usable and r.direction[1] > 0.5 and r.direction[2] > 0.4
