"""nuScenes categories <-> the project's classes.

The paper forecasts "only classes that may contain moving objects": car, pedestrian, truck, trailer,
motorcycle, bicycle, bus, learned in that order in the per-class setting (by label count). The map is
the devkit's own `category_to_detection_name` restricted to those seven, so the devkit's detection and
tracking classes and ours are the same objects:

    vehicle.car -> car; human.pedestrian.{adult, child, construction_worker, police_officer} -> pedestrian;
    vehicle.truck -> truck; vehicle.trailer -> trailer; vehicle.motorcycle -> motorcycle;
    vehicle.bicycle -> bicycle; vehicle.bus.{bendy, rigid} -> bus.

Dropped: vehicle.construction (the devkit's construction_vehicle), vehicle.emergency.*, strollers,
wheelchairs, animals, barriers, cones, debris, pushable objects and bicycle racks. One extra, off by
default: human.pedestrian.personal_mobility <-> the simulated world's `scooter` (the devkit does not
evaluate it), so simulated data survives an export and import whole.
"""

from __future__ import annotations

from ...errors import UsageError

# The paper's seven classes, in the per-class incremental order (car first: most labels).
PAPER_CLASSES: tuple[str, ...] = ("car", "pedestrian", "truck", "trailer", "motorcycle", "bicycle", "bus")
EXTRA_CLASSES: tuple[str, ...] = ("scooter",)
IMPORTABLE_CLASSES: tuple[str, ...] = PAPER_CLASSES + EXTRA_CLASSES

# Every object category of nuScenes v1.0 (the export writes this table whole).
CATEGORIES: tuple[tuple[str, str], ...] = (
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "A small, electric or self-propelled vehicle, e.g. skateboard, segway, scooter."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene in order to redirect traffic."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull, e.g. dolleys, wheel barrows."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, SUVs."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
)

CATEGORY_TO_CLASS: dict[str, str] = {
    "vehicle.car": "car",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.truck": "truck",
    "vehicle.trailer": "trailer",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "human.pedestrian.personal_mobility": "scooter",
}

# Export: the category a project class is written as.
CLASS_TO_CATEGORY: dict[str, str] = {
    "car": "vehicle.car", "pedestrian": "human.pedestrian.adult", "truck": "vehicle.truck",
    "trailer": "vehicle.trailer", "motorcycle": "vehicle.motorcycle", "bicycle": "vehicle.bicycle",
    "bus": "vehicle.bus.rigid", "scooter": "human.pedestrian.personal_mobility",
}

# The devkit's detection / tracking name of a class (the seven are named alike; scooter has none).
DEVKIT_NAME: dict[str, str] = {c: c for c in PAPER_CLASSES}

# Attributes (nuScenes v1.0) and which apply to which class, for the export.
ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
MOVING_SPEED_M_S = 0.5  # export: faster than this over ground is "moving" / "with_rider"


def attribute_for(label: str, speed_m_s: float) -> str | None:
    """The attribute the export writes for a box: from its class and speed (the sim has no rider flag)."""
    moving = speed_m_s > MOVING_SPEED_M_S
    if label in ("car", "truck", "trailer", "bus"):
        return "vehicle.moving" if moving else "vehicle.parked"
    if label in ("motorcycle", "bicycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if label == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None


def parse_classes(names: str | list[str] | tuple[str, ...] | None, flag: str = "--classes") -> tuple[str, ...]:
    """Validate a class list (comma-separated or repeated); None -> the paper's seven. Keeps the given order."""
    if names is None:
        return PAPER_CLASSES
    items = names.split(",") if isinstance(names, str) else [p for n in names for p in n.split(",")]
    chosen = list(dict.fromkeys(n.strip().lower() for n in items if n.strip()))
    unknown = [n for n in chosen if n not in IMPORTABLE_CLASSES]
    if unknown:
        raise UsageError(f"{flag}: unknown class {', '.join(unknown)}",
                         f"nuScenes maps onto: {', '.join(IMPORTABLE_CLASSES)}")
    if not chosen:
        raise UsageError(f"{flag} names no class", f"nuScenes maps onto: {', '.join(IMPORTABLE_CLASSES)}")
    return tuple(chosen)
