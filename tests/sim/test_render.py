"""The renderer: occlusion, visibility, light and weather, masks restricted to labelled objects."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge_omen.sim.agents import Parked
from edge_omen.sim.look import sample_look
from edge_omen.sim.render import Renderer
from edge_omen.sim.rig import preset
from edge_omen.sim.scene import SceneOptions, sample_world
from edge_omen.sim.shapes import model_for

CAR = (4.6, 1.9, 1.6)


def _two_cars_ahead(look=None):
    """An empty straight street, and two cars ahead of the ego in its lane (15 m and 24 m)."""
    rng = np.random.default_rng(8)
    world = sample_world(rng, SceneOptions(layout="straight", ego_plan="drive", density=0.0, time_of_day="day",
                                           weather="clear"))
    world.agents, world.models = [], {}
    ego = world.ego
    for tid, ahead in ((1, 15.0), (2, 24.0)):
        x, y, h = ego.route.path.at(ego.s + ahead, ego.d)
        world.agents.append(Parked(tid, "car", CAR, x, y, h))
        world.models[tid] = model_for("car", CAR, rng)
    scene = world.scene if look is None else dataclasses.replace(world.scene, look=look)
    return scene, world.state()


def _render(scene, state, seed=0, **kw):
    return Renderer(scene, preset("surround").calibrations(), np.random.default_rng(seed)).render(state, **kw)


def test_the_nearer_car_hides_most_of_the_farther_one():
    scene, state = _two_cars_ahead()
    frame = _render(scene, state)
    assert frame.visibility[1] == pytest.approx(1.0)
    assert 0.0 <= frame.visibility[2] < 0.5
    front = frame.masks["CAM_FRONT"]
    assert np.count_nonzero(front == 1) > 4 * np.count_nonzero(front == 2)
    assert set(np.unique(frame.masks["CAM_BACK"]).tolist()) == {0}


def test_objects_outside_mask_ids_are_drawn_but_not_labelled():
    scene, state = _two_cars_ahead()
    frame = _render(scene, state, mask_ids={1})
    assert set(np.unique(frame.masks["CAM_FRONT"]).tolist()) == {0, 1}
    hidden = _render(scene, state, mask_ids={2})
    assert set(np.unique(hidden.masks["CAM_FRONT"]).tolist()) <= {0, 2}
    assert hidden.pixels[2] == frame.pixels[2] == 0, "an unlabelled object still hides what is behind it"
    assert np.array_equal(hidden.images["CAM_FRONT"], frame.images["CAM_FRONT"])


def test_rendering_is_deterministic_and_seeded():
    scene, state = _two_cars_ahead()
    a, b, c = _render(scene, state, 1), _render(scene, state, 1), _render(scene, state, 2)
    for cam in a.images:
        assert np.array_equal(a.images[cam], b.images[cam]) and np.array_equal(a.masks[cam], c.masks[cam])
    assert any(not np.array_equal(a.images[cam], c.images[cam]) for cam in a.images), "sensor noise is seeded"


def test_night_is_darker_and_fog_flattens_the_far_scene():
    rng = np.random.default_rng(0)
    day_scene, state = _two_cars_ahead(sample_look(rng, "day", "clear"))
    night_scene, _ = _two_cars_ahead(sample_look(rng, "night", "clear"))
    fog_scene, _ = _two_cars_ahead(dataclasses.replace(sample_look(rng, "day", "fog"), fog_m=20.0))
    day, night, fog = (_render(s, state) for s in (day_scene, night_scene, fog_scene))
    mean = lambda f: np.mean([img.mean() for img in f.images.values()])  # noqa: E731
    assert mean(night) < 0.5 * mean(day)
    contrast = lambda f: np.mean([img.astype(float).std() for img in f.images.values()])  # noqa: E731
    assert contrast(fog) < 0.75 * contrast(day)
    for cam in day.masks:
        assert np.array_equal(day.masks[cam], night.masks[cam]), "light changes pixels, not geometry"
