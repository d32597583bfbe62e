"""How a scene looks: time of day, weather, palettes of ground and buildings, sensor character."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .classes import BGR

TimeOfDay = Literal["day", "dusk", "night"]
Weather = Literal["clear", "overcast", "rain", "fog"]
TIMES: tuple[TimeOfDay, ...] = ("day", "dusk", "night")
TIME_SHARE = (0.65, 0.15, 0.20)
WEATHERS: tuple[Weather, ...] = ("clear", "overcast", "rain", "fog")
WEATHER_SHARE = (0.5, 0.25, 0.13, 0.12)
District = Literal["suburb", "city", "industrial"]
DISTRICTS: tuple[District, ...] = ("suburb", "city", "industrial")

ASPHALT: tuple[BGR, ...] = ((88, 88, 90), (70, 72, 75), (105, 104, 100), (60, 62, 66))
PAVEMENT: tuple[BGR, ...] = ((160, 165, 168), (135, 140, 150), (150, 150, 140), (120, 135, 160))
VERGE: tuple[BGR, ...] = ((60, 120, 80), (70, 110, 110), (90, 130, 140), (100, 150, 120), (120, 140, 150))
FACADES: dict[District, tuple[BGR, ...]] = {
    "suburb": ((190, 210, 225), (160, 190, 210), (120, 140, 170), (200, 200, 200), (140, 170, 150)),
    "city": ((150, 150, 155), (110, 120, 140), (70, 90, 130), (180, 175, 170), (120, 110, 100)),
    "industrial": ((150, 150, 150), (110, 130, 130), (90, 100, 120), (170, 170, 160)),
}


@dataclass(frozen=True)
class Look:
    time_of_day: TimeOfDay
    weather: Weather
    district: District
    ambient: float  # multiplier on surface colours (1 = overcast noon)
    sun: tuple[float, float, float]  # unit vector towards the sun, map frame
    sun_strength: float  # how much faces towards the sun gain
    sky_top: BGR
    sky_horizon: BGR
    fog_m: float | None  # distance at which fog hides ~63 % of the scene
    haze_m: float  # the same for the always-present distance haze
    rain: float  # 0..1 density of streaks
    noise_std: float  # sensor noise, grey levels
    asphalt: BGR
    pavement: BGR
    verge: BGR
    marking: BGR
    facades: tuple[BGR, ...]
    headlights: bool  # vehicles and the ego light the scene

    @property
    def dark(self) -> bool:
        return self.time_of_day == "night"


def sample_look(rng: np.random.Generator, time_of_day: TimeOfDay | None = None, weather: Weather | None = None
                ) -> Look:
    tod = time_of_day or TIMES[int(rng.choice(len(TIMES), p=TIME_SHARE))]
    wx = weather or WEATHERS[int(rng.choice(len(WEATHERS), p=WEATHER_SHARE))]
    district = DISTRICTS[int(rng.integers(len(DISTRICTS)))]
    azimuth = float(rng.uniform(-math.pi, math.pi))
    elevation = {"day": float(rng.uniform(0.4, 1.1)), "dusk": float(rng.uniform(0.05, 0.2)), "night": 0.6}[tod]
    sun = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation))
    ambient = {"day": 1.0, "dusk": 0.62, "night": 0.28}[tod] * float(rng.uniform(0.9, 1.1))
    sun_strength = {"clear": 0.45, "overcast": 0.12, "rain": 0.06, "fog": 0.05}[wx] * (0.2 if tod == "night" else 1.0)
    if tod == "day":
        top, horizon = (205, 150, 95), (235, 210, 185)
    elif tod == "dusk":
        top, horizon = (140, 90, 80), (120, 160, 235)
    else:
        top, horizon = (30, 15, 10), (60, 45, 40)
    if wx in ("overcast", "rain", "fog"):
        grey = {"day": 200, "dusk": 130, "night": 40}[tod]
        top, horizon = (grey - 25, grey - 25, grey - 28), (grey, grey, grey - 5)
    if wx == "rain":
        ambient *= 0.8
    fog_m = float(rng.uniform(35.0, 110.0)) if wx == "fog" else None
    return Look(
        time_of_day=tod, weather=wx, district=district, ambient=ambient, sun=sun, sun_strength=sun_strength,
        sky_top=top, sky_horizon=horizon, fog_m=fog_m, haze_m=float(rng.uniform(350.0, 700.0)),
        rain=float(rng.uniform(0.4, 1.0)) if wx == "rain" else 0.0,
        noise_std={"day": 2.5, "dusk": 4.0, "night": 7.0}[tod] * float(rng.uniform(0.8, 1.3)),
        asphalt=ASPHALT[int(rng.integers(len(ASPHALT)))], pavement=PAVEMENT[int(rng.integers(len(PAVEMENT)))],
        verge=VERGE[int(rng.integers(len(VERGE)))], marking=(225, 228, 230),
        facades=FACADES[district], headlights=tod != "day" or wx == "fog",
    )
