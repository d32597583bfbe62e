"""A gallery of every class as the cameras see it: one row per class, moving and parked, three headings.

Each object stands alone on an empty street in front of the front camera, at a distance that fits its
size, so a person can check that the classes look different (shape, proportions, colour).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .agents import Parked
from .classes import CLASSES, PARKED_HEIGHT
from .render import Renderer
from .rig import SURROUND, Preset
from .scene import SceneOptions, sample_world
from .shapes import model_for

TILE = Preset("gallery", (SURROUND[0],), 384, 144, 1, "one front camera for the class gallery")
DISTANCE_M = {"bus": 19.0, "trailer": 21.0, "truck": 14.0, "car": 11.0}
DEFAULT_DISTANCE_M = 8.0
POSES = ((True, 0.6), (True, 2.6), (False, math.pi / 2))  # (ridden / moving, heading relative to the road)


def class_gallery(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    world = sample_world(rng, SceneOptions(layout="straight", ego_plan="drive", density=0.0, time_of_day="day",
                                           weather="clear"))
    ego = world.ego
    assert ego.route is not None
    cams = TILE.calibrations()
    renderer = Renderer(world.scene, cams, np.random.default_rng(seed))
    rows = []
    for label, spec in CLASSES.items():
        tiles = []
        for k, (ridden, turn) in enumerate(POSES):
            size = spec.size if ridden else (spec.size[0], spec.size[1], PARKED_HEIGHT.get(label, spec.size[2]))
            ahead = DISTANCE_M.get(label, DEFAULT_DISTANCE_M) + ego.size[0] / 2
            x, y, h = ego.route.path.at(ego.s + ahead, ego.d)
            world.agents = [Parked(1, label, size, x, y, h + turn)]
            world.models = {1: model_for(label, size, np.random.default_rng(seed * 10 + k), ridden=ridden,
                                         tractor=label == "truck" and k == 1)}
            img = renderer.render(world.state()).images[cams[0].name]
            text = f"{label}, {'moving' if ridden else 'parked'}"
            cv2.rectangle(img, (0, 0), (8 + 9 * len(text), 22), (25, 25, 25), -1)
            cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(img)
        rows.append(np.hstack(tiles))
    return np.vstack(rows)
