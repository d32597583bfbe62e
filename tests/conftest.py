import os

# Tests must not be slowed down by torch or OpenCV grabbing more threads than the machine has.
os.environ.setdefault("OMP_NUM_THREADS", "2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def make_video():
    """A small MJPG .avi of flat grey frames (frame i has value i * step), as a camera's `file:` source."""
    def make(path, frames=12, step=20, size=(80, 60)):
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
        for i in range(frames):
            vw.write(np.full((size[1], size[0], 3), i * step, np.uint8))
        vw.release()
        return path

    return make
