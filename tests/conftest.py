import os

# `make test` runs one pytest worker per core (pytest-xdist): a test process, or a process a test starts,
# that takes more threads than its worker's share of the cores only makes every worker wait at barriers.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
os.environ.setdefault("OMP_NUM_THREADS", str(max(1, min(2, (os.cpu_count() or 1) // WORKERS))))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)  # for the session and module fixtures too, which run before the fixture below


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tests build tiny models, for which a second thread only waits; a test that sets another count (the
    thread tuner's) must not leave it to the tests after it."""
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(1)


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
