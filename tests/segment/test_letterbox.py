"""The hand-made letterbox is Ultralytics' LetterBox(auto=False, center=True), pixel for pixel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge_omen.segment.letterbox import PAD_VALUE, Letterbox, letterbox, to_input


def ultralytics_letterbox(img, new_shape):
    """Transcribed from ultralytics.data.augment.LetterBox.__call__ (auto=False, scaleup=True, center=True)."""
    shape = img.shape[:2]
    r = min(new_shape[0] / shape[0], new_shape[1] / shape[1])
    new_unpad = int(round(shape[1] * r)), int(round(shape[0] * r))
    dw, dh = new_shape[1] - new_unpad[0], new_shape[0] - new_unpad[1]
    dw /= 2
    dh /= 2
    if shape[::-1] != new_unpad:
        img = cv2.resize(img, new_unpad, interpolation=cv2.INTER_LINEAR)
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    return cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(114, 114, 114))


@pytest.mark.parametrize("src, dst", [
    ((900, 1600), (256, 704)), ((720, 1280), (256, 704)), ((90, 100), (64, 96)), ((96, 160), (96, 160)),
    ((37, 251), (96, 160)), ((1000, 333), (256, 256)), ((255, 703), (256, 704)), ((3, 5), (64, 64)),
])
def test_same_pixels_as_ultralytics(src, dst):
    img = np.random.default_rng(1).integers(0, 256, (*src, 3), dtype=np.uint8)
    got, lb = letterbox(img, dst)
    want = ultralytics_letterbox(img, dst)
    assert got.shape == (*dst, 3) and np.array_equal(got, want)
    nh, nw = lb.new_hw
    assert (got[:lb.top] == PAD_VALUE).all() and (got[lb.top + nh:] == PAD_VALUE).all()
    assert (got[:, :lb.left] == PAD_VALUE).all() and (got[:, lb.left + nw:] == PAD_VALUE).all()


def test_worked_examples():
    # nuScenes camera into a 256 x 704 input: r = 0.28444, 455 x 256, dw = 124.5 -> 124 left, 125 right
    lb = Letterbox.fit((900, 1600), (256, 704))
    assert lb.new_hw == (256, 455) and (lb.top, lb.left) == (0, 124)
    # half-pixel padding rounds with Python's round-half-even after the 0.1 shift: dh = 2.5 -> 2 top, 3 bottom
    lb = Letterbox.fit((91, 96), (96, 96))
    assert lb.new_hw == (91, 96) and lb.top == 2
    box = lb.boxes_to_source(np.array([[10.0, 2.0, 50.0, 40.0], [-5.0, -5.0, 200.0, 200.0]]))
    assert box.tolist() == [[10.0, 0.0, 50.0, 38.0], [0.0, 0.0, 96.0, 91.0]]  # clipped to the image


def test_input_tensor_is_rgb_over_255():
    img = np.zeros((64, 96, 3), np.uint8)
    img[:] = (10, 20, 30)  # BGR
    batch, (lb,) = to_input([img], (64, 96))
    assert batch.shape == (1, 3, 64, 96) and batch.dtype == np.float32
    assert batch[0, :, 5, 5].tolist() == [np.float32(30) / 255, np.float32(20) / 255, np.float32(10) / 255]
    assert (lb.r, lb.top, lb.left) == (1.0, 0, 0)
