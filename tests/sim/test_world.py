"""The motion models: following, signals, lane changes, crossings, parking, towing, ids."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edge_omen.sim.agents import KERB_WAIT_M, WALKER_LINGER_S, Driver, Parked, Towed, Walker
from edge_omen.sim.classes import CLASSES, PARKED_HEIGHT
from edge_omen.sim.ego import EGO_SIZE, Ego, EgoPlan
from edge_omen.sim.look import sample_look
from edge_omen.sim.roads import Crossing, SignalPlan, sample_map
from edge_omen.sim.scene import MAX_TRACK_ID, SceneOptions, sample_world
from edge_omen.sim.shapes import model_for
from edge_omen.sim.world import CORRIDOR_MARGIN_M, Scene, World

DT = 0.05


def _world(layout: str, seed: int = 0, signal: SignalPlan | None = None, lanes: int | None = None,
           ego_plan: str = "parked", ego_route: int = 0, ego_s: float = 120.0):
    rng = np.random.default_rng(seed)
    roadmap = sample_map(rng, layout)  # type: ignore[arg-type]
    while lanes is not None and roadmap.roads[0].lanes != lanes:
        roadmap = sample_map(rng, layout)  # type: ignore[arg-type]
    if signal is not None:
        roadmap = dataclasses.replace(roadmap, signal=signal)
    look = sample_look(rng, "day", "clear")
    scene = Scene(roadmap, look, (), (-300.0, -300.0, 300.0, 300.0), model_for("car", EGO_SIZE, rng))
    route = roadmap.routes[ego_route]
    ego = Ego(track_id=0, label="ego", size=EGO_SIZE, route=route, s=ego_s, v=0.0,
              plan=EgoPlan(ego_plan, 3.0, charging=True), kerb_d=route.kerb_d)  # type: ignore[arg-type]
    return World(scene, ego, [], {}), rng


def _add(world: World, agent, rng) -> None:
    world.agents.append(agent)
    world.models[agent.track_id] = model_for(agent.label, agent.size, rng)


def _run(world: World, seconds: float, each=None) -> None:
    for _ in range(int(round(seconds / DT))):
        world.step(DT)
        if each:
            each()


def test_a_driver_slows_behind_a_stopped_car_and_stops_without_touching_it():
    world, rng = _world("straight", ego_s=120.0)
    route = world.scene.roadmap.routes[0]
    x, y, h = route.path.at(150.0)
    _add(world, Parked(1, "car", (4.6, 1.9, 1.6), x, y, h), rng)
    follower = Driver(track_id=2, label="car", size=(4.6, 1.9, 1.6), route=route, s=60.0, v=12.0, v_des=12.0)
    _add(world, follower, rng)
    gaps = []
    _run(world, 25.0, lambda: gaps.append(150.0 - follower.s - 4.6))
    assert min(gaps) > 0.5, "the follower ran into the stopped car"
    assert follower.v < 0.05 and gaps[-1] < 6.0


def test_a_driver_stops_at_red_and_goes_on_green():
    plan = SignalPlan(green_s=10.0, amber_s=3.0, all_red_s=1.0, offset_s=0.0)  # group 0 green in [0, 10) s
    world, rng = _world("intersection", signal=plan, ego_route=0)
    route = next(r for r in world.scene.roadmap.routes if r.road == 0 and r.turn == "straight" and r.lane == 0
                 and r.path.xy[0, 0] < 0)
    assert route.stop_s is not None
    world.t = 14.0  # group 0 is red from 13 s to 27 s
    car = Driver(track_id=1, label="car", size=(4.6, 1.9, 1.6), route=route, s=route.stop_s - 60.0, v=10.0,
                 v_des=10.0)
    _add(world, car, rng)
    front = []
    _run(world, 12.0, lambda: front.append(car.s + 2.3))
    assert max(front) < route.stop_s + 0.3 and car.v < 0.05, "it did not wait at the stop line"
    _run(world, 8.0)  # green again from 28 s
    assert car.s > route.stop_s + 10.0


@pytest.mark.parametrize("label,size", [("car", (4.6, 1.9, 1.6)), ("bus", (12.0, 2.9, 3.4)),
                                        ("motorcycle", (2.1, 0.8, 1.5))])
def test_a_stop_and_go_vehicle_stands_for_its_hold_then_drives_on(label, size):
    """World 1.0 forgot the half length when it checked that a planned stop was reached: every
    stop-and-go vehicle and every bus at its stop stood there for good, and the queue behind it."""
    world, rng = _world("straight", ego_s=150.0)
    route = world.scene.roadmap.routes[0]
    car = Driver(track_id=1, label=label, size=size, route=route, s=60.0, v=10.0, v_des=10.0, stops=[(3.0, 4.0)])
    _add(world, car, rng)
    trace = []
    _run(world, 25.0, lambda: trace.append((world.t, car.v)))
    standing = [t for t, v in trace if v < 0.05]
    assert standing, "it never stopped"
    assert 3.5 < standing[-1] - standing[0] < 5.5, "it should stand for about its 4 s hold"
    assert trace[-1][1] > 9.0 and car.s > 150.0, "it should have driven on"


def test_a_walker_at_the_end_of_its_pavement_lingers_then_leaves():
    world, rng = _world("straight", ego_s=120.0)
    walk = next(w for w in world.scene.roadmap.walkways if w.kind == "pavement")
    path = min((walk.path, walk.path.reversed()),  # the direction that ends nearer the ego, within its range
               key=lambda p: math.hypot(p.at(p.length)[0] - world.ego.x, p.at(p.length)[1] - world.ego.y))
    ped = Walker(track_id=1, label="pedestrian", size=(0.7, 0.7, 1.75), path=path, s=path.length - 2.0,
                 v=1.0, v_des=1.0)
    _add(world, ped, rng)
    _run(world, 3.0 + WALKER_LINGER_S - 1.0)
    assert world.agents == [ped] and ped.v == 0.0 and ped.s == path.length, "it should stand at the end"
    _run(world, 2.0)
    assert world.agents == [] and 1 not in world.models, "it should have left"


def test_a_driver_passes_a_parked_trailer_that_only_reaches_into_its_margin():
    world, rng = _world("straight", ego_s=120.0)
    route = world.scene.roadmap.routes[0]
    size = (4.6, 1.9, 1.6)
    for tid, into_lane in ((1, 0.2), (2, -0.2)):  # 0.2 m into the 0.35 m margin; 0.2 m into the car's own path
        x, y, h = route.path.at(150.0, -(size[1] / 2 + 1.45 + CORRIDOR_MARGIN_M - 0.2 if into_lane > 0 else
                                        size[1] / 2 + 1.45 - 0.2))
        world.agents, world.models = [], {}
        _add(world, Parked(tid, "trailer", (12.0, 2.9, 3.7), x, y, h), rng)
        car = Driver(track_id=10, label="car", size=size, route=route, s=100.0, v=8.0, v_des=8.0)
        _add(world, car, rng)
        _run(world, 15.0)
        if into_lane > 0:
            assert car.s > 170.0, "a parked body beside the lane is no obstacle"
        else:
            assert car.s < 150.0 - 6.0 - 2.3 and car.v < 0.05, "a parked body in the car's path is"


def test_a_parked_ego_beside_busy_traffic_does_not_gather_agents():
    """Ten minutes parked (the live vehicle's days are longer): 1.0 gathered 122 agents here, 28 at the start."""
    world = sample_world(np.random.default_rng(1), SceneOptions(ego_plan="parked", duration_s=2000.0))
    counts = []
    for i in range(int(600.0 / 0.1)):
        world.step(0.1)
        if i % 500 == 0:
            counts.append(len(world.agents))
    assert max(counts[-4:]) < 2.5 * counts[0], counts


def test_a_lane_change_moves_the_car_one_lane_over_smoothly():
    world, rng = _world("straight", lanes=2, ego_s=120.0)
    route = next(r for r in world.scene.roadmap.routes if r.lane == 0)
    width = world.scene.roadmap.roads[0].lane_width
    car = Driver(track_id=1, label="car", size=(4.6, 1.9, 1.6), route=route, s=80.0, v=10.0, v_des=10.0,
                 lane_changes=[1.0])
    _add(world, car, rng)
    yaws = []
    _run(world, 10.0, lambda: yaws.append(car.yaw))
    assert car.d == pytest.approx(-width, abs=0.01)
    assert 0.05 < max(abs(np.array(yaws) - yaws[0])) < 0.4  # it turned, as a car does, and straightened again
    assert abs(yaws[-1] - yaws[0]) < 1e-6


def test_a_pedestrian_waits_at_the_kerb_for_green_then_crosses():
    plan = SignalPlan(green_s=10.0, amber_s=3.0, all_red_s=1.0, offset_s=0.0)
    world, rng = _world("intersection", signal=plan)
    walk = next(w for w in world.scene.roadmap.walkways if w.kind == "pavement" and w.road == 0 and w.crossings)
    c = walk.crossings[0]
    world.t = 14.0  # red for group 0 (the pavements along road 0 walk with it)
    ped = Walker(track_id=1, label="pedestrian", size=(0.7, 0.7, 1.75), path=walk.path, s=c.s0 - 6.0, v=1.3,
                 v_des=1.3, crossings=walk.crossings)
    _add(world, ped, rng)
    _run(world, 12.0)
    assert ped.s == pytest.approx(c.s0 - KERB_WAIT_M, abs=0.05) and ped.v == 0.0
    _run(world, 3.0)  # green from 28 s
    assert ped.s > c.s0, "it should set off on green"
    _run(world, 16.0)  # and finish crossing even if the light changes meanwhile
    assert ped.s > c.s1


def test_an_unsignalled_crossing_waits_for_a_gap():
    world, rng = _world("straight", ego_s=120.0)
    road = world.scene.roadmap.roads[0]
    route = world.scene.roadmap.routes[0]
    x, y, _ = road.axis.at(120.0, -(road.half_width + road.sidewalk_width / 2))
    x1, y1, _ = road.axis.at(120.0, road.half_width + road.sidewalk_width / 2)
    from edge_omen.sim.paths import Path, line

    path = Path(line((x, y), (x1, y1)))
    crossing = Crossing(road.sidewalk_width / 2, path.length - road.sidewalk_width / 2, None)
    ped = Walker(track_id=1, label="pedestrian", size=(0.7, 0.7, 1.75), path=path, s=0.0, v=1.2, v_des=1.2,
                 crossings=(crossing,))
    car = Driver(track_id=2, label="car", size=(4.6, 1.9, 1.6), route=route, s=95.0, v=9.0, v_des=9.0)
    _add(world, ped, rng)
    _add(world, car, rng)
    waited = []
    _run(world, 30.0, lambda: waited.append(ped.v == 0.0 and ped.s < crossing.s0))
    assert any(waited), "it should have let the car pass first"
    assert ped.s > crossing.s1


def test_a_parked_ego_stays_in_park_and_a_parking_one_ends_at_the_kerb_charging():
    world, _ = _world("straight", ego_plan="parked", ego_s=50.0)
    start = (world.ego.x, world.ego.y)
    _run(world, 5.0)
    s = world.ego.snapshot(world.t)
    assert (world.ego.x, world.ego.y) == start and s.gear == "P" and s.speed == 0.0 and s.ignition == "OFF"
    world, _ = _world("straight", ego_plan="drive_then_park", ego_s=50.0)
    world.ego.v = world.ego.v_des = 10.0
    _run(world, 30.0)
    s = world.ego.snapshot(world.t)
    assert s.gear == "P" and s.speed == 0.0 and s.ignition == "OFF" and s.charging
    assert world.ego.d == pytest.approx(world.ego.kerb_d, abs=0.01)


def test_a_towed_trailer_keeps_its_hitch_distance_and_leaves_with_its_tractor():
    world, rng = _world("curve", ego_s=120.0)
    route = world.scene.roadmap.routes[0]
    truck = Driver(track_id=1, label="truck", size=(6.2, 2.5, 3.4), route=route, s=60.0, v=8.0, v_des=8.0)
    trailer = Towed(track_id=2, label="trailer", size=(12.0, 2.9, 3.9), tractor=truck, hitch_m=-1.2)
    trailer.place()
    _add(world, truck, rng)
    _add(world, trailer, rng)

    def gap() -> None:
        a = truck.route.path.project(np.array([[truck.x, truck.y]]))[0][0]
        b = truck.route.path.project(np.array([[trailer.x, trailer.y]]))[0][0]
        assert a - b == pytest.approx(3.1 - 1.2 + 6.0, abs=0.3)

    _run(world, 10.0, gap)
    truck.s = route.path.length
    _run(world, 0.1)
    assert not any(a.track_id in (1, 2) for a in world.agents)


def test_track_ids_are_unique_never_reused_and_fit_a_16_bit_mask():
    world = sample_world(np.random.default_rng(3), SceneOptions(density=1.0))
    seen: dict[int, int] = {}
    for step in range(400):
        world.step(DT)
        for a in world.agents:
            assert seen.setdefault(a.track_id, id(a)) == id(a), "a track id was given to a second object"
            assert 1 <= a.track_id <= MAX_TRACK_ID and a.track_id in world.models
    assert len(seen) > 30


def test_density_and_only_shape_the_population():
    sparse = sample_world(np.random.default_rng(4), SceneOptions(density=0.0))
    dense = sample_world(np.random.default_rng(4), SceneOptions(density=1.0))
    assert len(dense.agents) > 2 * len(sparse.agents)
    only = sample_world(np.random.default_rng(4), SceneOptions(density=1.0, only=("bus", "scooter")))
    assert only.agents and {a.label for a in only.agents} <= {"bus", "scooter"}


@pytest.mark.parametrize("label", list(CLASSES))
@pytest.mark.parametrize("ridden", [True, False])
def test_every_model_fits_its_box_and_has_a_solid_centre(label, ridden):
    size = CLASSES[label].size if ridden else (*CLASSES[label].size[:2], PARKED_HEIGHT.get(label, CLASSES[label].size[2]))
    for seed in range(3):
        m = model_for(label, size, np.random.default_rng(seed), ridden=ridden, tractor=label == "truck" and ridden)
        assert m.contains_centre()
        extent = np.abs(m.boxes).max(axis=(0, 1))
        assert extent[0] <= size[0] / 2 + 1e-9 and extent[1] <= size[1] / 2 + 1e-9
        assert m.boxes[:, 0, 2].min() >= 0.0 and m.boxes[:, 1, 2].max() <= size[2] + 1e-9


def test_step_refuses_a_non_positive_dt():
    world, _ = _world("straight")
    with pytest.raises(ValueError, match="dt > 0"):
        world.step(0.0)
    assert math.isfinite(world.t)


def test_without_traffic_only_the_ego_moves_and_the_inflow_resumes_in_its_rhythm():
    world = sample_world(np.random.default_rng(3), SceneOptions(duration_s=120.0, ego_plan="park_then_drive"))
    assert world.ego.plan.switch_t < 250.0
    for _ in range(40):
        world.step(DT)
    before = [(a.track_id, a.x, a.y) for a in world.agents]
    t0, ego_s0 = world.t, world.ego.s
    for _ in range(int(round(300 / DT))):  # five minutes parked with the cameras off
        world.step(DT, traffic=False)
    assert [(a.track_id, a.x, a.y) for a in world.agents] == before  # frozen, and nothing spawned
    assert world.t == pytest.approx(t0 + 300.0) and world.ego.s != ego_s0  # the ego drove off meanwhile
    calls = []
    spawn = world._spawn
    world._spawn = lambda w: (calls.append(w.t), spawn(w))
    for _ in range(int(round(2.0 / DT))):
        world.step(DT)
    assert len(calls) == 2  # once a second, as before the pause: not 300 seconds' worth at once
