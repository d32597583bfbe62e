"""The simulated world records its roads as an HD map would: lanes where its vehicles drive, in their
direction, within centimetres of the world's own paths."""

from __future__ import annotations

import numpy as np
import pytest

from edge_omen.sequence.reader import SequenceReader
from edge_omen.sim.roads import LAYOUTS, MAP_TOLERANCE_M, lane_map, sample_map


def nearest(p: np.ndarray, line: np.ndarray) -> tuple[float, float]:
    """(distance from point p to the polyline, the polyline's direction there)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
    i = int(d.argmin())
    return float(d[i]), float(np.arctan2(ab[i, 1], ab[i, 0]))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_each_line_keeps_to_the_worlds_path_within_the_tolerance(layout):
    roadmap = sample_map(np.random.default_rng(3), layout)
    m = lane_map(roadmap)
    paths = [r.path for r in roadmap.routes] + [w.path for w in roadmap.walkways]
    assert [ln.kind for ln in m.lanes] == ["lane"] * len(roadmap.routes) + [w.kind for w in roadmap.walkways]
    assert len({ln.lane_id for ln in m.lanes}) == len(m.lanes)
    for ln, path in zip(m.lanes, paths):
        line = np.asarray(ln.points)
        assert np.allclose(line[0], path.xy[0], atol=1e-3) and np.allclose(line[-1], path.xy[-1], atol=1e-3)
        worst = max(nearest(p, line)[0] for p in path.xy)
        assert worst <= MAP_TOLERANCE_M + 1e-3
        assert len(line) <= len(path.xy)
    if layout == "straight":  # a straight lane is its two ends
        assert all(len(ln.points) == 2 for ln in m.lanes if ln.kind == "lane")


@pytest.mark.parametrize("case", ["night_fog_junction", "pull_out"])
def test_moving_vehicles_drive_on_the_recorded_lanes_in_their_direction(sim_files, case):
    off, turn = [], []
    for kf in SequenceReader(sim_files[case]).keyframes(with_images=False):
        assert kf.lane_map is not None
        lanes = kf.lane_map.in_ego_frame(kf.ego_pose)
        for b in kf.gt_boxes:
            if b.label in ("car", "truck", "bus") and np.hypot(*b.velocity) > 2.0:
                d, heading = min((nearest(np.asarray(b.center[:2]), ln) for ln in lanes), key=lambda x: x[0])
                off.append(d)
                turn.append(abs((b.yaw - heading + np.pi) % (2 * np.pi) - np.pi))
    assert len(off) >= 10
    assert np.median(off) < 0.05 and max(off) < 2.0  # on a lane's centre, or changing to the next one
    assert np.degrees(np.median(turn)) < 2.0 and np.degrees(max(turn)) < 20.0
