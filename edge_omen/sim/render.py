"""Rendering a world state into camera images, instance masks and per-object visibility, with OpenCV.

Per camera: the background (sky, ground texture looked up through precomputed ground rays, distance
haze and the ego's headlight pool folded into two per-pixel terms), then every object's parts and
panels painted far to near (objects sorted by the distance from the camera to their footprint, parts
by layer, back faces culled, faces clipped at the near plane), then fog by depth, rain, vignette,
exposure and sensor noise. The instance mask is painted with the same polygons (track id, 0 for
scenery), so occlusion in the mask is exactly the occlusion in the image. Visibility of an object is
its visible mask pixels over the pixels it would cover alone, summed over cameras.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry
from ..sequence.records import CameraCalibration
from .ground import GroundTexture, paint_ground, surface_light
from .look import Look
from .shapes import LAMP, LIT_WINDOW, SIGNAL_AMBER, SIGNAL_GREEN, SIGNAL_RED, WINDOW, Model
from .world import Scene, WorldState

NEAR_M = 0.15
OBJECT_RANGE_M = 130.0
PROP_RANGE_M = {"building": 220.0, "tree": 90.0, "lamp": 70.0, "signal": 90.0}  # beyond: a pixel or less
GROUND_MAX_M = 600.0
SHIFT = 4  # fixed-point bits: polygons are drawn with 1/16 px precision
SCALE = float(1 << SHIFT)
HEADLIGHT_GAIN = 2.4  # ground lit by the ego's headlights at night, relative to ambient
OBJECT_HEADLIGHT_GAIN = 2.0
FRONT_BUMPER_M = 3.75  # from base_link
VIGNETTE = 0.22
SIGNAL_ON = {SIGNAL_RED: (40, 40, 255), SIGNAL_AMBER: (30, 190, 255), SIGNAL_GREEN: (120, 255, 60)}
SIGNAL_PHASE = {SIGNAL_RED: "red", SIGNAL_AMBER: "amber", SIGNAL_GREEN: "green"}
DARK_LAMP = (45, 45, 45)

# Box corner i has x = max if i & 1, y = max if i & 2, z = max if i & 4.
FACES = np.array([[1, 3, 7, 5], [0, 4, 6, 2], [2, 6, 7, 3], [0, 1, 5, 4], [4, 5, 7, 6], [0, 2, 3, 1]])
FACE_NORMALS = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
_BITS = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], bool)  # (8, 3)


@dataclass(frozen=True)
class Frame:
    """One rendered instant: per camera BGR image and uint16 instance mask; per object visibility."""

    images: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    visibility: dict[int, float]  # track id -> fraction of the object visible over all cameras
    pixels: dict[int, int]  # track id -> visible mask pixels over all cameras


@dataclass(frozen=True)
class _Prepared:
    corners: np.ndarray  # (P, 8, 3)
    layers: np.ndarray  # (P,)


def _prepare(model: Model) -> _Prepared:
    lo, hi = model.boxes[:, 0], model.boxes[:, 1]
    return _Prepared(np.where(_BITS[None], hi[:, None, :], lo[:, None, :]), model.layers)


class _View:
    """One camera's fixed quantities: intrinsics, rays to the ground, background terms, sensor."""

    def __init__(self, cal: CameraCalibration, look: Look, tex: GroundTexture, rng: np.random.Generator) -> None:
        self.cal = cal
        self.name = cal.name
        self.w, self.h = cal.width, cal.height
        self.k = cal.k_matrix
        self.cam_from_ego = cal.ego_to_camera()
        ego_from_cam = cal.extrinsic.matrix()
        u, v = np.meshgrid(np.arange(self.w, dtype=np.float64), np.arange(self.h, dtype=np.float64))  # centres
        rays_cam = np.stack([(u - self.k[0, 2]) / self.k[0, 0], (v - self.k[1, 2]) / self.k[1, 1],
                             np.ones_like(u)], axis=-1)
        rays = rays_cam @ ego_from_cam[:3, :3].T  # (H, W, 3) in ego axes
        origin = ego_from_cam[:3, 3]
        dz = rays[..., 2]
        t = np.where(dz < -1e-6, -origin[2] / np.minimum(dz, -1e-6), np.inf)
        dist = t * np.linalg.norm(rays, axis=-1)
        ground = dist < GROUND_MAX_M
        self.ground = ground
        gx = origin[0] + t * rays[..., 0]
        gy = origin[1] + t * rays[..., 1]
        self.gx = np.where(ground, gx, 0.0).astype(np.float32)
        self.gy = np.where(ground, gy, 0.0).astype(np.float32)
        self.tx = self.w / 2 / self.k[0, 0]
        self.ty = self.h / 2 / self.k[1, 1]
        elev = np.arcsin(np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), -1, 1))
        self._background_terms(look, dist, elev, ground)
        self._sensor(look, rng)

    def _background_terms(self, look: Look, dist: np.ndarray, elev: np.ndarray, ground: np.ndarray) -> None:
        """img = ground_texture * A + B: haze (and fog) by distance, sky by elevation, headlight pool."""
        extinction = dist / look.haze_m + (dist / look.fog_m if look.fog_m else 0.0)
        haze = np.where(ground, 1.0 - np.exp(-np.minimum(extinction, 50.0)), 1.0)[..., None]
        horizon = np.array(look.sky_horizon, np.float64)
        top = np.array(look.sky_top, np.float64)
        mix = np.clip(elev / 0.45, 0.0, 1.0)[..., None]
        sky = horizon * (1 - mix) + top * mix
        if look.fog_m:
            sky = horizon * 0.85 + sky * 0.15
        pool = np.zeros(ground.shape)
        if look.headlights:
            xf = self.gx - FRONT_BUMPER_M
            cone = np.exp(-(self.gy / (0.35 * np.maximum(xf, 0.0) + 0.9)) ** 2) * np.exp(-np.maximum(xf, 0) / 22.0)
            pool = np.where(ground & (xf > 0), cone, 0.0) * HEADLIGHT_GAIN * (1.0 if look.dark else 0.4)
        g = ground[..., None]
        self.a = np.where(g, (1.0 - haze) * (1.0 + pool[..., None]), 0.0).astype(np.float32) * np.ones(3, np.float32)
        self.b = np.where(g, haze * horizon, sky).astype(np.float32)
        self.fog_colour = tuple(float(c) for c in horizon)

    def _sensor(self, look: Look, rng: np.random.Generator) -> None:
        yy, xx = np.mgrid[0:self.h, 0:self.w]
        r2 = ((xx - self.w / 2) / (self.w / 2)) ** 2 + ((yy - self.h / 2) / (self.w / 2)) ** 2
        vignette = 1.0 - VIGNETTE * r2
        balance = rng.uniform(0.95, 1.05, 3) * rng.uniform(0.92, 1.08)
        self.gain = (vignette[..., None] * balance[None, None]).astype(np.float32)
        self.noise = rng.normal(0.0, look.noise_std, (2 * self.h, 2 * self.w, 3)).astype(np.float32)


class Renderer:
    """Renders states of one scene through one camera rig."""

    def __init__(self, scene: Scene, cameras: list[CameraCalibration], rng: np.random.Generator) -> None:
        self.scene = scene
        self.look = scene.look
        self.rng = rng
        self.texture = paint_ground(scene, rng)
        self.border = tuple(float(c) * surface_light(scene.look, 1.0, scene.look.sun[2]) for c in scene.look.verge)
        self.views = [_View(c, scene.look, self.texture, rng) for c in cameras]
        self._cache: weakref.WeakKeyDictionary[Model, _Prepared] = weakref.WeakKeyDictionary()
        self._boxes: dict[int, tuple[int, int, int, int]] = {}  # this camera's pixel box of each labelled object
        props = scene.props
        self._prop_xyz = np.array([(p.x, p.y, p.model.size[2] / 2) for p in props]).reshape(-1, 3)
        self._prop_yaw = np.array([p.yaw for p in props])
        self._prop_r = np.array([p.model.radius for p in props])
        self._prop_half = np.array([(p.model.size[0] / 2, p.model.size[1] / 2) for p in props]).reshape(-1, 2)
        self._prop_reach = np.array([PROP_RANGE_M.get(p.kind, OBJECT_RANGE_M) for p in props])
        sx, sy, sz = scene.look.sun
        self._sun = np.array([sx, sy, sz])

    def prepared(self, model: Model) -> _Prepared:
        p = self._cache.get(model)
        if p is None:
            p = self._cache[model] = _prepare(model)
        return p

    def render(self, state: WorldState, mask_ids: set[int] | None = None) -> Frame:
        """Images, masks and visibility; objects outside `mask_ids` (if given) are drawn as scenery (id 0)."""
        ego = state.ego
        world_from_ego = geometry.make_transform(geometry.rot_z(ego.yaw), (ego.x, ego.y, 0.0))
        ego_from_world = geometry.invert(world_from_ego)
        objs = state.objects
        n = len(objs)
        obj_xyz = np.array([(o.x, o.y, o.size[2] / 2) for o in objs]).reshape(n, 3)
        obj_yaw = np.array([o.yaw for o in objs])
        obj_r = np.array([o.model.radius for o in objs])
        obj_half = np.array([(o.size[0] / 2, o.size[1] / 2) for o in objs]).reshape(n, 2)
        models = [o.model for o in objs] + [p.model for p in self.scene.props]
        ids = [o.track_id if mask_ids is None or o.track_id in mask_ids else 0 for o in objs]
        ids += [0] * len(self.scene.props)
        xyz = np.concatenate([obj_xyz, self._prop_xyz])
        yaw = np.concatenate([obj_yaw, self._prop_yaw])
        radius = np.concatenate([obj_r, self._prop_r])
        half = np.concatenate([obj_half, self._prop_half])
        reach = np.concatenate([np.full(n, OBJECT_RANGE_M), self._prop_reach])
        ego_xy = (xyz[:, :2] - (ego.x, ego.y)) @ geometry.rot_z(ego.yaw)[:2, :2]  # (M, 2) in ego axes
        boost = self._headlight_boost(ego_xy)
        images, masks = {}, {}
        full: dict[int, int] = {}
        seen: dict[int, int] = {}
        for view in self.views:
            cam_from_world = view.cam_from_ego @ ego_from_world
            img, mask = self._draw_view(view, world_from_ego, cam_from_world, models, ids, xyz, yaw, radius,
                                        half, reach, boost, state, full, seen)
            images[view.name], masks[view.name] = img, mask
        visibility = {o.track_id: (seen.get(o.track_id, 0) / full[o.track_id] if full.get(o.track_id) else 0.0)
                      for o in objs}
        return Frame(images, masks, {k: min(v, 1.0) for k, v in visibility.items()},
                     {o.track_id: seen.get(o.track_id, 0) for o in objs})

    # --- one camera -----------------------------------------------------------------------------

    def _background(self, view: _View, world_from_ego: np.ndarray) -> np.ndarray:
        r = world_from_ego
        wx = r[0, 0] * view.gx + r[0, 1] * view.gy + r[0, 3]
        wy = r[1, 0] * view.gx + r[1, 1] * view.gy + r[1, 3]
        mu, mv = self.texture.pixel(wx, wy)
        g = cv2.remap(self.texture.image, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=self.border)
        out = g.astype(np.float32) * view.a + view.b
        return np.clip(out, 0, 255).astype(np.uint8)

    def _draw_view(self, view: _View, world_from_ego: np.ndarray, cam_from_world: np.ndarray,
                   models: list[Model], ids: list[int], xyz: np.ndarray, yaw: np.ndarray, radius: np.ndarray,
                   half: np.ndarray, reach: np.ndarray, boost: np.ndarray, state: WorldState,
                   full: dict[int, int], seen: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
        img = self._background(view, world_from_ego)
        mask = np.zeros((view.h, view.w), np.uint16)
        fog = self.look.fog_m is not None
        depth = np.zeros((view.h, view.w), np.float32) if fog else None
        scratch = np.zeros((view.h, view.w), np.uint8)
        rot, tr = cam_from_world[:3, :3], cam_from_world[:3, 3]
        pc = xyz @ rot.T + tr
        sx, sy = math.sqrt(1 + view.tx ** 2), math.sqrt(1 + view.ty ** 2)
        keep = (pc[:, 2] > -radius) & (pc[:, 2] < reach + radius) & \
            (np.abs(pc[:, 0]) - view.tx * pc[:, 2] < radius * sx) & (np.abs(pc[:, 1]) - view.ty * pc[:, 2] < radius * sy)
        cam_w = -rot.T @ tr  # camera centre in the map frame
        rel = cam_w[None, :2] - xyz[:, :2]
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
        dist = np.hypot(lx - np.clip(lx, -half[:, 0], half[:, 0]), ly - np.clip(ly, -half[:, 1], half[:, 1]))
        idx = np.flatnonzero(keep)
        for i in idx[np.argsort(-dist[idx], kind="stable")]:
            polys = self._draw_object(view, img, mask, depth, models[i], ids[i], xyz[i], yaw[i], rot, tr,
                                      boost[i], state)
            tid = ids[i]
            if tid and polys:
                self._count_full(scratch, polys, tid, full)
        for tid, box in list(self._boxes.items()):
            u0, v0, u1, v1 = box
            seen[tid] = seen.get(tid, 0) + int(np.count_nonzero(mask[v0:v1, u0:u1] == tid))
        self._boxes.clear()
        return self._post(view, img, depth), mask

    def _count_full(self, scratch: np.ndarray, polys: list[np.ndarray], tid: int, full: dict[int, int]) -> None:
        pts = np.concatenate(polys) / SCALE
        h, w = scratch.shape
        u0, v0 = max(int(pts[:, 0].min()) - 1, 0), max(int(pts[:, 1].min()) - 1, 0)
        u1, v1 = min(int(pts[:, 0].max()) + 2, w), min(int(pts[:, 1].max()) + 2, h)
        if u0 >= u1 or v0 >= v1:
            return
        scratch[v0:v1, u0:u1] = 0
        for p in polys:
            cv2.fillConvexPoly(scratch, p, 1, cv2.LINE_8, SHIFT)
        area = int(np.count_nonzero(scratch[v0:v1, u0:u1]))
        if area:
            full[tid] = full.get(tid, 0) + area
            self._boxes[tid] = (u0, v0, u1, v1)

    def _draw_object(self, view: _View, img: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, model: Model,
                     tid: int, xyz: np.ndarray, yaw: float, rot: np.ndarray, tr: np.ndarray, boost: float,
                     state: WorldState) -> list[np.ndarray]:
        prep = self.prepared(model)
        c, s = math.cos(yaw), math.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        r_obj = rot @ rz
        t_obj = rot @ np.array([xyz[0], xyz[1], 0.0]) + tr
        pts = prep.corners @ r_obj.T + t_obj  # (P, 8, 3)
        in_front = pts[..., 2] >= NEAR_M  # (P, 8)
        uv = _pixels(pts, view.k)  # (P, 8, 2)
        normals = FACE_NORMALS @ r_obj.T  # (6, 3)
        centres = np.add.reduce(pts[:, FACES], axis=2) * 0.25  # (P, 6, 3)
        facing = np.einsum("pfk,fk->pf", centres, normals) < 0.0
        light = self._light(FACE_NORMALS @ rz.T) * boost  # (6,)
        colours = np.minimum(model.colours[:, None, :] * light[None, :, None], 255.0).tolist()  # (P, 6, 3)
        order = np.lexsort((-np.add.reduce(pts[..., 2], axis=1), prep.layers))
        polys: list[np.ndarray] = []
        depths = centres[..., 2].tolist()
        facing_l = facing.tolist()
        any_front, all_front = in_front.any(axis=1).tolist(), in_front.all(axis=1).tolist()
        for p in order.tolist():
            if not any_front[p]:
                continue
            for f in range(6):
                if not facing_l[p][f]:
                    continue
                idx = FACES[f]
                if all_front[p] or in_front[p, idx].all():
                    poly = uv[p, idx]
                else:
                    poly = _project(pts[p, idx], view.k)
                    if poly is None:
                        continue
                self._fill(img, mask, depth, poly, colours[p][f], tid, depths[p][f])
                polys.append(poly)
        if len(model.panels):
            polys += self._panels(view, img, mask, depth, model, tid, r_obj, t_obj, rz, boost, state)
        return polys

    def _panels(self, view: _View, img: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, model: Model,
                tid: int, r_obj: np.ndarray, t_obj: np.ndarray, rz: np.ndarray, boost: float,
                state: WorldState) -> list[np.ndarray]:
        quads = model.panels @ r_obj.T + t_obj  # (Q, 4, 3)
        normals = model.normals @ r_obj.T
        centres = np.add.reduce(quads, axis=1) * 0.25
        show = np.flatnonzero(((centres * normals).sum(-1) < 0.0) & (quads[..., 2] >= NEAR_M).all(axis=1))
        if len(show) == 0:
            return []
        uv = _pixels(quads[show], view.k)
        look = self.look
        glowing = look.dark or look.time_of_day == "dusk" or look.fog_m is not None
        lights = (self._light(model.normals[show] @ rz.T) * boost).tolist()
        out = []
        kinds = model.panel_kinds[show].tolist()
        window = model.panel_kinds[show] == WINDOW
        batched = int(np.count_nonzero(window)) > 1
        if batched:
            # Windows of one object never overlap each other: one call per facade, and one for the lit ones.
            n = model.normals[show]
            axis = np.abs(n).argmax(axis=1)
            facade = 2 * axis + (n[np.arange(len(n)), axis] < 0)
            key = np.where(model.lit[show] & look.dark, 6, facade)
            for k in np.unique(key[window]).tolist():
                js = np.flatnonzero(window & (key == k))
                polys = list(uv[js])
                if k == 6:
                    colour = list(map(float, LIT_WINDOW))
                else:
                    colour = [min(float(v), 255.0) for v in model.panel_colours[show[js[0]]] * lights[js[0]]]
                cv2.fillPoly(img, polys, colour, cv2.LINE_AA, SHIFT)
                cv2.fillPoly(mask, polys, tid, cv2.LINE_8, SHIFT)
                if depth is not None:
                    cv2.fillPoly(depth, polys, float(centres[show[js[0]], 2]), cv2.LINE_8, SHIFT)
                out += polys
        for j, q in enumerate(show.tolist()):
            if batched and kinds[j] == WINDOW:
                continue
            kind = kinds[j]
            base = model.panel_colours[q]
            if kind == LAMP:
                colour = base if glowing else base * min(lights[j] * 0.8, 1.0)
            elif kind == WINDOW and look.dark and model.lit[q]:
                colour = LIT_WINDOW
            elif kind in SIGNAL_ON:
                group = int(model.panel_groups[q])
                on = state.signal is not None and state.signal[group] == SIGNAL_PHASE[kind]
                colour = SIGNAL_ON[kind] if on else DARK_LAMP
            else:
                colour = base * lights[j]
            self._fill(img, mask, depth, uv[j], [min(float(v), 255.0) for v in colour], tid, float(centres[q, 2]))
            out.append(uv[j])
        return out

    def _light(self, normals: np.ndarray) -> np.ndarray:
        """surface_light of map-frame normals (N, 3)."""
        return surface_light(self.look, normals[:, 2], normals @ self._sun)

    @staticmethod
    def _fill(img: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, poly: np.ndarray,
              colour: list[float], tid: int, z: float) -> None:
        cv2.fillConvexPoly(img, poly, colour, cv2.LINE_AA, SHIFT)
        cv2.fillConvexPoly(mask, poly, tid, cv2.LINE_8, SHIFT)
        if depth is not None:
            cv2.fillConvexPoly(depth, poly, z, cv2.LINE_8, SHIFT)

    def _headlight_boost(self, ego_xy: np.ndarray) -> np.ndarray:
        """Objects ahead of the ego are lit by its headlights in the dark."""
        if not self.look.headlights:
            return np.ones(len(ego_xy))
        x = ego_xy[:, 0] - FRONT_BUMPER_M
        cone = (x > 0) & (np.abs(ego_xy[:, 1]) < 0.45 * x + 2.0)
        gain = OBJECT_HEADLIGHT_GAIN * (1.0 if self.look.dark else 0.4)
        return 1.0 + np.where(cone, gain * np.exp(-np.maximum(x, 0) / 18.0), 0.0)

    # --- after the geometry ---------------------------------------------------------------------

    def _post(self, view: _View, img: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        look = self.look
        out = img.astype(np.float32)
        if depth is not None and look.fog_m:
            f = np.where(depth > 0, 1.0 - np.exp(-depth / look.fog_m), 0.0).astype(np.float32)[..., None]
            out = out * (1.0 - f) + np.array(view.fog_colour, np.float32) * f
        if look.rain:
            out = self._rain(view, out)
        out *= view.gain
        oy = int(self.rng.integers(view.h))
        ox = int(self.rng.integers(view.w))
        out += view.noise[oy:oy + view.h, ox:ox + view.w]
        return np.clip(out, 0, 255).astype(np.uint8)

    def _rain(self, view: _View, out: np.ndarray) -> np.ndarray:
        out = cv2.GaussianBlur(out, (3, 3), 0.7) * 0.9
        streaks = np.zeros_like(out)
        count = int(self.look.rain * 70 * view.w * view.h / (256 * 96))
        x = self.rng.uniform(0, view.w, count)
        y = self.rng.uniform(-10, view.h, count)
        length = self.rng.uniform(4, 12, count) * view.h / 96
        tilt = self.rng.normal(0.15, 0.05)
        for xi, yi, li in zip(x, y, length):
            cv2.line(streaks, (int(xi), int(yi)), (int(xi + tilt * li), int(yi + li)), (70.0, 70.0, 70.0), 1)
        return out + streaks


def _pixels(pts: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) in front of the near plane -> fixed-point pixels (..., 2) int32."""
    # With z >= NEAR_M, |u| stays far inside int32 for any point within kilometres of the camera.
    z = np.maximum(pts[..., 2], NEAR_M)
    out = np.empty(pts.shape[:-1] + (2,), np.int32)
    out[..., 0] = (k[0, 0] * pts[..., 0] / z + k[0, 2]) * SCALE
    out[..., 1] = (k[1, 1] * pts[..., 1] / z + k[1, 2]) * SCALE
    return out


def _project(quad: np.ndarray, k: np.ndarray) -> np.ndarray | None:
    """Camera-frame polygon (4, 3) -> fixed-point pixel polygon, clipped at the near plane."""
    z = quad[:, 2]
    if (z < NEAR_M).any():
        quad = _clip_near(quad)
        if len(quad) < 3:
            return None
        z = quad[:, 2]
    return _pixels(quad, k)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman against the plane z = NEAR_M (keep z >= NEAR_M)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)
