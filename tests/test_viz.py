"""The pictures: titled panels, colour keys, a note on an empty prediction, the loss plot's edge cases, and the camera
mosaic's order against the synthetic ring's geometry."""

import math

import numpy as np
import pytest
import torch

from stgs.classes import EMPTY
from stgs.data.synthetic import SyntheticWorld
from stgs.viz import (
    EMPTY_NOTE,
    birds_eye_figure,
    camera_mosaic,
    classes_in,
    colour_key,
    figure,
    loss_plot,
    note,
    save,
)


def _dark_pixels(im) -> int:
    a = np.asarray(im.convert("L"))
    return int((a < 60).sum())


def test_figure_lays_out_titled_panels():
    a, b = torch.zeros(10, 20, 3), torch.ones(12, 30, 3)
    plain = figure([[("a", a), ("b", b)]])
    titled = figure([[("a", a), ("b", b)]], title="two panels", row_labels=["row"], key=[4, 11], caption="c")
    assert plain.width >= 20 + 30 and plain.height >= 12
    assert titled.width > plain.width and titled.height > plain.height  # the row label, title, key and caption
    assert figure([[("a", a)]], scale=3).width >= 60


def test_an_empty_prediction_says_so_on_its_picture():
    gt = torch.full((8, 8, 4), EMPTY)
    gt[:, :, 0] = 11
    empty = torch.full_like(gt, EMPTY)
    with_note = birds_eye_figure(empty, gt, title="t")
    predicted = birds_eye_figure(gt, gt, title="t")
    # the left panel of an empty prediction holds the note's text; a prediction holds none
    left = lambda im: im.crop((0, 40, im.width // 2, im.height - 60))  # noqa: E731
    assert _dark_pixels(left(with_note)) > _dark_pixels(left(predicted)) + 50
    assert "nothing predicted" in EMPTY_NOTE
    assert note(torch.ones(50, 200, 3), "x").size == (200, 50)


def test_colour_key_names_the_classes_shown_and_wraps():
    labels = torch.tensor([[[0, 4, EMPTY, 11]]])
    assert classes_in(labels) == [4, 11]  # neither the empty class nor the ignored "others"
    one, many = colour_key([4], 300), colour_key(list(range(1, 17)), 300)
    assert one.width == many.width == 300 and many.height > one.height


HISTORIES = [[], [2.0], [3.0, float("nan"), 1.0], [1.0] * 5, [5 * math.exp(-i / 9) for i in range(50)]]


@pytest.mark.parametrize("losses", HISTORIES)
def test_loss_plot_draws_any_history(losses, tmp_path):
    im = loss_plot(losses, width=400, height=240)
    assert im.size == (400, 240)
    save(str(tmp_path / "loss.png"), im)
    assert (tmp_path / "loss.png").stat().st_size > 0


def test_camera_mosaic_reads_left_to_right_as_the_ring_does():
    world = SyntheticWorld(seed=0)
    names = world.camera_names()
    assert names[:2] == ["front", "front-left"] and names[-1] == "front-right"
    # a point ahead and to the left is on the left of the front image and on the right of camera 1's: camera 1 sits
    # left of the front camera, so the mosaic's top row is front-left, front, front-right
    cams = world.cameras()
    point = torch.tensor([10.0, 5.0, 0.0, 1.0], dtype=torch.float64)
    u = [float((cams[n] @ point)[0] / (cams[n] @ point)[2]) for n in (0, 1)]
    W = world.image_size[1]
    assert u[0] < W / 2 < u[1] < W
    images = torch.stack([torch.full((3, 2, 2), n / 10) for n in range(6)])
    mosaic = camera_mosaic(images)
    top = [float(mosaic[0, 2 * i, 0]) for i in range(3)]
    assert [names[round(v * 10)] for v in top] == ["front-left", "front", "front-right"]
