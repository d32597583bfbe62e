"""Class names: av2's 26 evaluation categories, the project's classes, and the map between them.

Every metric works on av2 category names internally, because av2's class speeds
(`CATEGORY_TO_VELOCITY_M_PER_S`, av2 0.3.6 `evaluation/forecasting/constants.py`) set the forecasting
tolerances. Inputs may use either vocabulary; `canonical()` turns a name into its av2 category or raises
(the vocabularies overlap, see there for the order).

The project map (docs/metrics.md says why): car, pedestrian, truck, bus map to the av2 category of the
same name, trailer to VEHICULAR_TRAILER. The two-wheelers (motorcycle, bicycle) and the e-scooter, the
paper's motivating new class, are forecast because they are ridden and move, so they map to av2's rider
categories, MOTORCYCLIST, BICYCLIST and WHEELED_RIDER ("person riding a wheeled device: skateboard,
scooter, segway"), whose class speeds set the tolerances; av2 keeps the unridden MOTORCYCLE / BICYCLE /
WHEELED_DEVICE for parked ones, which the project does not tell apart. The simulated world
(edge_omen/sim/classes.py) uses the same map.
"""

from __future__ import annotations

from ..errors import BadInput

# av2 0.3.6, evaluation/forecasting/constants.py, in av2's own (alphabetical) order.
CATEGORY_TO_VELOCITY_M_PER_S: dict[str, float] = {
    "ARTICULATED_BUS": 4.58,
    "BICYCLE": 0.97,
    "BICYCLIST": 3.61,
    "BOLLARD": 0.02,
    "BOX_TRUCK": 2.59,
    "BUS": 3.10,
    "CONSTRUCTION_BARREL": 0.03,
    "CONSTRUCTION_CONE": 0.02,
    "DOG": 0.72,
    "LARGE_VEHICLE": 1.56,
    "MESSAGE_BOARD_TRAILER": 0.41,
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": 0.03,
    "MOTORCYCLE": 1.58,
    "MOTORCYCLIST": 4.08,
    "PEDESTRIAN": 0.80,
    "REGULAR_VEHICLE": 2.36,
    "SCHOOL_BUS": 4.44,
    "SIGN": 0.05,
    "STOP_SIGN": 0.09,
    "STROLLER": 0.91,
    "TRUCK": 2.76,
    "TRUCK_CAB": 2.36,
    "VEHICULAR_TRAILER": 1.72,
    "WHEELCHAIR": 1.50,
    "WHEELED_DEVICE": 0.37,
    "WHEELED_RIDER": 2.03,
}
AV2_CATEGORIES: tuple[str, ...] = tuple(CATEGORY_TO_VELOCITY_M_PER_S)

# Project class -> av2 category. Injective, so av2 -> project is well defined too.
PROJECT_TO_AV2: dict[str, str] = {
    "car": "REGULAR_VEHICLE",
    "pedestrian": "PEDESTRIAN",
    "truck": "TRUCK",
    "trailer": "VEHICULAR_TRAILER",
    "bus": "BUS",
    "motorcycle": "MOTORCYCLIST",
    "bicycle": "BICYCLIST",
    "scooter": "WHEELED_RIDER",  # the e-scooter, ridden
}
AV2_TO_PROJECT: dict[str, str] = {v: k for k, v in PROJECT_TO_AV2.items()}
# Other spellings of project classes accepted on input.
_ALIASES: dict[str, str] = {"e-scooter": "scooter", "escooter": "scooter", "e_scooter": "scooter"}

# nuScenes detection/tracking evaluation ranges (detection_cvpr_2019 / tracking_nips_2019 configs) for the
# project classes; classes without a nuScenes counterpart use DEFAULT_DETECTION_RANGE_M.
DETECTION_RANGE_M: dict[str, float] = {
    "REGULAR_VEHICLE": 50.0,
    "TRUCK": 50.0,
    "BUS": 50.0,
    "VEHICULAR_TRAILER": 50.0,
    "PEDESTRIAN": 40.0,
    "MOTORCYCLIST": 40.0,
    "BICYCLIST": 40.0,
    "WHEELED_RIDER": 40.0,  # the e-scooter: a two-wheeler, like bicycle and motorcycle
}
DEFAULT_DETECTION_RANGE_M = 50.0


def canonical(name: object, where: str = "") -> str:
    """The av2 category of a class name.

    The two vocabularies overlap ("bicycle" is a project class, BICYCLE an av2 category), so the order
    matters: a name written exactly as an av2 category (upper case, as av2 writes them) is that
    category; otherwise a project class or alias in any letter case; otherwise an av2 category in any
    letter case ("regular_vehicle"). So "bicycle" -> BICYCLIST and "BICYCLE" -> BICYCLE.
    """
    if not isinstance(name, str) or not name.strip():
        raise BadInput(f"{where}: class name {name!r} is not a non-empty string")
    stripped = name.strip()
    if stripped in CATEGORY_TO_VELOCITY_M_PER_S:
        return stripped
    lower = stripped.lower()
    lower = _ALIASES.get(lower, lower)
    if lower in PROJECT_TO_AV2:
        return PROJECT_TO_AV2[lower]
    if stripped.upper() in CATEGORY_TO_VELOCITY_M_PER_S:
        return stripped.upper()
    raise BadInput(f"{where}: unknown class {name!r}",
                   "use an av2 category (e.g. REGULAR_VEHICLE) or a project class "
                   f"({', '.join(PROJECT_TO_AV2)})")


def project_name(category: str) -> str:
    """The project's name of an av2 category where it has one, else the av2 name itself."""
    return AV2_TO_PROJECT.get(category, category)


def class_speed(category: str) -> float:
    return CATEGORY_TO_VELOCITY_M_PER_S[category]


def detection_range(category: str) -> float:
    return DETECTION_RANGE_M.get(category, DEFAULT_DETECTION_RANGE_M)
