"""Procedural street scene (world frame z up, street along x) with static surfaces and dynamic objects.

Layout [m]: road y ∈ [-5, 5] at z = 0 with a crosswalk x ∈ [-2.5, 2.5] (0.5 m stripes along x); raised sidewalks
(z = 0.15) y ∈ [5, 9] and [-9, -5]; building façades at y = ±9 (brick and plaster with repetitive windows, one
textureless plain segment), closing walls at x = ±40; hedges, trees (foliage texture) and a plain kiosk on the north
sidewalk; everything else is sky. Dynamic objects move on the road inside ``DYNAMIC_REGION_XY_M`` (they may pass
through each other; they never leave the region).

All geometry is made of one-sided planar quads (parallelograms ``origin + s·e1 + t·e2``, s, t ∈ [0, 1], visible from
the side of the normal e1 × e2); boxes are 5 or 6 quads with outward normals. Each quad carries a material (texture and
texel size), a semantic class id (``CLASS_TABLE``) and an instance id (0 = static "stuff", 1.. = dynamic objects).

Dynamic objects follow a seeded sequence of **discrete actions** from ``ACTION_NAMES`` (8 entries), each with a time
span; the cyclist is rigid, the walker is articulated (legs and arms swing about hips and shoulders while it moves).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.geometry import so3_batch as _so3
from genie4d_core.synth.textures import TEXTURE_SIZE, TextureAtlas, build_texture_atlas


@dataclass(frozen=True)
class SemanticClass:
    """One row of the class table."""

    class_id: int
    """Label value written in the label images."""
    name: str
    """Class name."""
    dynamic: bool
    """True for classes whose instances move."""
    color_rgb: tuple[int, int, int]
    """Colour for visualising label images."""


CLASS_TABLE: tuple[SemanticClass, ...] = (
    SemanticClass(0, "sky", False, (135, 180, 235)),
    SemanticClass(1, "road", False, (128, 64, 128)),
    SemanticClass(2, "crosswalk", False, (255, 255, 255)),
    SemanticClass(3, "sidewalk", False, (244, 35, 232)),
    SemanticClass(4, "building", False, (70, 70, 70)),
    SemanticClass(5, "vegetation", False, (107, 142, 35)),
    SemanticClass(6, "plain_wall", False, (190, 153, 153)),
    SemanticClass(7, "cyclist", True, (119, 11, 32)),
    SemanticClass(8, "pedestrian", True, (220, 20, 60)),
)
"""Semantic classes (label image values). 0 = sky is also the label of every pixel without a surface."""
CLASS_IDS = {c.name: c.class_id for c in CLASS_TABLE}
DYNAMIC_CLASS_IDS: tuple[int, ...] = tuple(c.class_id for c in CLASS_TABLE if c.dynamic)
"""Class ids of the dynamic classes (objects that move: cyclist, pedestrian)."""

ACTION_NAMES: tuple[str, ...] = ("forward", "back", "left", "right", "turn_left", "turn_right", "stop", "jump")
"""The discrete action set (index = action id), shared by every dynamic object (at most 8 actions)."""

DYNAMIC_REGION_XY_M = ((-7.0, 7.0), (-0.5, 4.5))
"""(x range, y range) [m] that dynamic objects stay inside (their footprint centre, with a 0.5 m margin)."""

_SUN_DIR_WORLD = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
_AMBIENT, _DIFFUSE = 0.55, 0.5


@dataclass(frozen=True)
class Material:
    """How a quad is textured."""

    name: str
    """Material name."""
    texture: str
    """Texture name in the atlas (``textures.TEXTURE_NAMES``)."""
    tile_u_m: float
    """Surface length [m] covered by one texture tile along u (the quad's e1 direction)."""
    tile_v_m: float
    """Surface length [m] covered by one texture tile along v (e2)."""
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel gain applied to the texture (RGB)."""


@dataclass(frozen=True, eq=False)
class QuadSet:
    """Q planar quads ``origin + s·e1 + t·e2`` (s, t ∈ [0, 1]) in one frame (world unless stated)."""

    origin_m: np.ndarray
    """(Q, 3) corner at s = t = 0 [m]."""
    e1_m: np.ndarray
    """(Q, 3) first edge (texture u direction) [m]."""
    e2_m: np.ndarray
    """(Q, 3) second edge (texture v direction) [m]; the visible side is along e1 × e2."""
    material: np.ndarray
    """(Q,) int32 index into the scene's materials."""
    class_id: np.ndarray
    """(Q,) int32 semantic class id."""
    instance_id: np.ndarray
    """(Q,) int32 instance id (0 = static)."""

    def __len__(self) -> int:
        return int(self.origin_m.shape[0])

    @property
    def normal(self) -> np.ndarray:
        """(Q, 3) unit normals (visible side)."""
        n = np.cross(self.e1_m, self.e2_m)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def area_m2(self) -> np.ndarray:
        """(Q,) areas [m²]."""
        return np.linalg.norm(np.cross(self.e1_m, self.e2_m), axis=-1)

    @staticmethod
    def concat(sets: list[QuadSet]) -> QuadSet:
        return QuadSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in
                         ("origin_m", "e1_m", "e2_m", "material", "class_id", "instance_id")))


def box_faces(box_min_m: np.ndarray, size_m: np.ndarray, bottom: bool = True) -> tuple[np.ndarray, ...]:
    """Outward quads of an axis-aligned box: (F, 3) origins, e1, e2 with F = 6 (5 without the bottom face).
    Side faces have e1 horizontal and e2 up (+z), so textures stand upright."""
    x0, y0, z0 = (float(v) for v in box_min_m)
    sx, sy, sz = (float(v) for v in size_m)
    x1, y1, z1 = x0 + sx, y0 + sy, z0 + sz
    faces = [((x1, y0, z0), (0, sy, 0), (0, 0, sz)), ((x0, y1, z0), (0, -sy, 0), (0, 0, sz)),
             ((x1, y1, z0), (-sx, 0, 0), (0, 0, sz)), ((x0, y0, z0), (sx, 0, 0), (0, 0, sz)),
             ((x0, y0, z1), (sx, 0, 0), (0, sy, 0))]
    if bottom:
        faces.append(((x0, y1, z0), (sx, 0, 0), (0, -sy, 0)))
    arr = np.array(faces, dtype=float)
    return arr[:, 0], arr[:, 1], arr[:, 2]


@dataclass(frozen=True, eq=False)
class BoxPart:
    """One rigid box of a dynamic object, in its part frame; the part frame sits at ``pivot_m`` in the object frame
    and turns about its y axis by ``swing_gain`` × the object's swing angle (limbs) — 0 for rigid parts."""

    name: str
    """Part name (torso, left_leg, ...)."""
    box_min_m: np.ndarray
    """(3,) box corner with the smallest coordinates, part frame [m]."""
    size_m: np.ndarray
    """(3,) box size along the part axes [m]."""
    material: int
    """Material index."""
    pivot_m: np.ndarray
    """(3,) part-frame origin in the object frame [m] (hip / shoulder for limbs)."""
    swing_gain: float = 0.0
    """Multiplier of the swing angle (signs make legs and arms alternate)."""


# Per kind and action: body-frame velocity vx, vy [m/s], yaw rate [rad/s], limb swing amplitude [rad], hop height [m].
_KINEMATICS: dict[str, dict[str, tuple[float, float, float, float, float]]] = {
    "walker": {"forward": (1.3, 0.0, 0.0, 0.45, 0.0), "back": (-0.7, 0.0, 0.0, 0.3, 0.0),
               "left": (0.0, 0.6, 0.0, 0.2, 0.0), "right": (0.0, -0.6, 0.0, 0.2, 0.0),
               "turn_left": (0.0, 0.0, 1.2, 0.15, 0.0), "turn_right": (0.0, 0.0, -1.2, 0.15, 0.0),
               "stop": (0.0, 0.0, 0.0, 0.0, 0.0), "jump": (0.0, 0.0, 0.0, 0.0, 0.25)},
    "cyclist": {"forward": (3.5, 0.0, 0.0, 0.0, 0.0), "back": (-0.8, 0.0, 0.0, 0.0, 0.0),
                "turn_left": (2.0, 0.0, 0.7, 0.0, 0.0), "turn_right": (2.0, 0.0, -0.7, 0.0, 0.0),
                "stop": (0.0, 0.0, 0.0, 0.0, 0.0)},
}
_SPAN_MS = {"walker": (800, 2500), "cyclist": (800, 2000)}
_STRIDE_HZ = 0.9
_HOP_PERIOD_S = 0.5
_TAPER_S = 0.2


def _integrate_planar(x: float, y: float, h: float, vx: float, vy: float, w: float, dt: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form pose after dt of constant body velocity (vx, vy) and yaw rate w, from (x, y, heading h)."""
    h1 = h + w * dt
    if abs(w) < 1e-12:
        sc, ss = np.cos(h) * dt, np.sin(h) * dt
    else:
        sc, ss = (np.sin(h1) - np.sin(h)) / w, -(np.cos(h1) - np.cos(h)) / w
    return x + sc * vx - ss * vy, y + ss * vx + sc * vy, h1


@dataclass(frozen=True, eq=False)
class MotionPlan:
    """Piecewise-constant action sequence of one object; segment k covers [t0_s[k], t1_s[k])."""

    kind: str
    """Object kind (``walker`` or ``cyclist``), selects the action kinematics."""
    t0_s: np.ndarray
    """(S,) segment start [s since sequence start] (multiples of 1 ms)."""
    t1_s: np.ndarray
    """(S,) segment end [s]."""
    action: np.ndarray
    """(S,) int action index into ACTION_NAMES."""
    start_xyh: np.ndarray
    """(S, 3) planar pose (x [m], y [m], heading [rad]) at each segment start."""

    def evaluate(self, t_s: float) -> tuple[float, float, float, float, float]:
        """(x, y, z, heading, swing_rad) at t_s (z > 0 only while jumping)."""
        k = int(np.clip(np.searchsorted(self.t0_s, t_s, side="right") - 1, 0, len(self.t0_s) - 1))
        name = ACTION_NAMES[int(self.action[k])]
        vx, vy, w, swing_amp, hop = _KINEMATICS[self.kind][name]
        t0, t1 = float(self.t0_s[k]), float(self.t1_s[k])
        dt = float(np.clip(t_s - t0, 0.0, t1 - t0))
        x, y, h = (float(v) for v in _integrate_planar(*self.start_xyh[k], vx, vy, w, np.array(dt)))
        taper = min(1.0, dt / _TAPER_S, max(t1 - t0 - dt, 0.0) / _TAPER_S)
        swing = swing_amp * taper * np.sin(2.0 * np.pi * _STRIDE_HZ * dt)
        z = hop * taper * abs(np.sin(np.pi * dt / _HOP_PERIOD_S))
        return x, y, z, h, float(swing)


def plan_actions(rng: np.random.Generator, kind: str, duration_s: float, start_xyh: tuple[float, float, float]
                 ) -> MotionPlan:
    """Seeded action sequence covering [0, duration_s] that keeps the object inside DYNAMIC_REGION_XY_M."""
    allowed = [ACTION_NAMES.index(a) for a in ACTION_NAMES if a in _KINEMATICS[kind]]
    weights = np.array([3.0 if ACTION_NAMES[a] == "forward" else 1.0 for a in allowed])
    stop = ACTION_NAMES.index("stop")
    (xlo, xhi), (ylo, yhi) = DYNAMIC_REGION_XY_M
    end_ms = round(duration_s * 1000.0)
    t_ms, state = 0, start_xyh
    t0s, t1s, acts, starts = [], [], [], []
    while t_ms < max(end_ms, 1):
        span = int(rng.integers(_SPAN_MS[kind][0], _SPAN_MS[kind][1] + 1))
        span = min(span, max(end_ms, 1) - t_ms)
        first = int(rng.choice(allowed, p=weights / weights.sum()))
        # The sampled action first, then the other moving actions (random order), "stop" last: it always fits.
        order = [first] + [int(a) for a in rng.permutation(allowed) if int(a) not in (first, stop)] + [stop]
        chosen, end_state = stop, state
        for a in order:
            vx, vy, w, _, _ = _KINEMATICS[kind][ACTION_NAMES[a]]
            dts = np.linspace(0.0, span / 1000.0, 9)
            xs, ys, hs = _integrate_planar(*state, vx, vy, w, dts)
            if np.all((xs >= xlo) & (xs <= xhi) & (ys >= ylo) & (ys <= yhi)):
                chosen, end_state = a, (float(xs[-1]), float(ys[-1]), float(np.mod(hs[-1] + np.pi, 2 * np.pi) - np.pi))
                break
        t0s.append(t_ms / 1000.0)
        t1s.append((t_ms + span) / 1000.0)
        acts.append(chosen)
        starts.append(state)
        t_ms += span
        state = end_state
    return MotionPlan(kind, np.array(t0s), np.array(t1s), np.array(acts, dtype=np.int64), np.array(starts))


@dataclass(frozen=True, eq=False)
class DynamicObject:
    """A moving object: boxes in its object frame (x forward, y left, z up, origin on the ground) driven by a plan."""

    instance_id: int
    """Instance id (>= 1) written in instance images."""
    class_id: int
    """Semantic class id."""
    kind: str
    """``cyclist`` (rigid) or ``walker`` (articulated)."""
    parts: tuple[BoxPart, ...]
    """The object's boxes."""
    plan: MotionPlan
    """Its action sequence."""

    def T_world_parts(self, t_s: float) -> np.ndarray:
        """(P, 4, 4) pose of each part frame in the world at t_s."""
        x, y, z, h, swing = self.plan.evaluate(t_s)
        T_wo = np.eye(4)
        T_wo[:3, :3] = _so3.rot_z(np.array(h))
        T_wo[:3, 3] = (x, y, z)
        out = np.empty((len(self.parts), 4, 4))
        for i, p in enumerate(self.parts):
            T_op = np.eye(4)
            T_op[:3, :3] = _so3.rot_y(np.array(p.swing_gain * swing))
            T_op[:3, 3] = p.pivot_m
            out[i] = T_wo @ T_op
        return out


@dataclass(frozen=True, eq=False)
class Scene:
    """Static quads + dynamic objects + materials + textures. ``quads_at(t)`` lists all quads in a fixed order:
    static quads first, then each object's parts' faces (so a quad's index is its primitive id in every frame)."""

    static: QuadSet
    """World-frame static quads."""
    objects: tuple[DynamicObject, ...]
    """Dynamic objects (instance ids 1..)."""
    materials: tuple[Material, ...]
    """Materials, indexed by QuadSet.material."""
    atlas: TextureAtlas
    """Texture atlas (RGB or mono)."""
    part_faces: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]
    """Per object: (P, F, 3) part-frame face origins, e1, e2 (F = 6)."""

    @property
    def n_quads(self) -> int:
        return len(self.static) + sum(o_.shape[0] * o_.shape[1] for o_, _, _ in self.part_faces)

    def object_quad_offsets(self) -> list[int]:
        """First primitive id of each object's faces."""
        offs, k = [], len(self.static)
        for o_, _, _ in self.part_faces:
            offs.append(k)
            k += o_.shape[0] * o_.shape[1]
        return offs

    def quads_at(self, t_s: float) -> QuadSet:
        """All quads (world frame) at t_s [s since sequence start]."""
        sets = [self.static]
        for obj, (o_, e1, e2) in zip(self.objects, self.part_faces, strict=True):
            T = obj.T_world_parts(t_s)  # (P, 4, 4)
            R, t = T[:, None, :3, :3], T[:, None, :3, 3]
            n = o_.shape[0] * o_.shape[1]
            mats = np.repeat([p.material for p in obj.parts], o_.shape[1])
            sets.append(QuadSet(
                (np.einsum("pfij,pfj->pfi", np.broadcast_to(R, (*o_.shape, 3)), o_) + t).reshape(n, 3),
                np.einsum("pfij,pfj->pfi", np.broadcast_to(R, (*e1.shape, 3)), e1).reshape(n, 3),
                np.einsum("pfij,pfj->pfi", np.broadcast_to(R, (*e2.shape, 3)), e2).reshape(n, 3),
                mats.astype(np.int32), np.full(n, obj.class_id, np.int32), np.full(n, obj.instance_id, np.int32)))
        return QuadSet.concat(sets)

    def material_arrays(self) -> dict[str, np.ndarray]:
        """Per material: texture index, inverse texel sizes [texels/m] and tint, as arrays for vectorised shading."""
        tex = np.array([self.atlas.index(m.texture) for m in self.materials], np.int32)
        inv_u = np.array([TEXTURE_SIZE / m.tile_u_m for m in self.materials], np.float32)
        inv_v = np.array([TEXTURE_SIZE / m.tile_v_m for m in self.materials], np.float32)
        tint = np.array([m.tint for m in self.materials], np.float32)
        return {"texture": tex, "inv_texel_u": inv_u, "inv_texel_v": inv_v, "tint": tint}

    def describe(self) -> dict:
        """JSON-ready description (class table, materials, objects, static quads count)."""
        return {
            "classes": [{"id": c.class_id, "name": c.name, "dynamic": c.dynamic, "color_rgb": list(c.color_rgb)}
                        for c in CLASS_TABLE],
            "actions": [{"index": i, "name": n} for i, n in enumerate(ACTION_NAMES)],
            "dynamic_region_xy_m": [list(r) for r in DYNAMIC_REGION_XY_M],
            "n_static_quads": len(self.static),
            "materials": [{"name": m.name, "texture": m.texture, "tile_u_m": m.tile_u_m, "tile_v_m": m.tile_v_m,
                           "tint": list(m.tint)} for m in self.materials],
            "objects": [{"instance_id": o.instance_id, "class_id": o.class_id,
                         "class_name": CLASS_TABLE[o.class_id].name, "kind": o.kind,
                         "parts": [{"name": p.name, "box_min_m": [float(v) for v in p.box_min_m],
                                    "size_m": [float(v) for v in p.size_m], "pivot_m": [float(v) for v in p.pivot_m],
                                    "swing_gain": p.swing_gain, "material": self.materials[p.material].name}
                                   for p in o.parts]} for o in self.objects],
        }


def quad_shade(normals_world: np.ndarray) -> np.ndarray:
    """(Q, 3) unit normals -> (Q,) Lambert shading factor under the fixed sun."""
    return (_AMBIENT + _DIFFUSE * np.maximum(normals_world @ _SUN_DIR_WORLD, 0.0)).astype(np.float32)


class _Builder:
    def __init__(self) -> None:
        self.materials: list[Material] = []
        self.quads: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = []

    def material(self, m: Material) -> int:
        self.materials.append(m)
        return len(self.materials) - 1

    def quad(self, o: tuple[float, ...], e1: tuple[float, ...], e2: tuple[float, ...], mat: int, cls: str) -> None:
        self.quads.append((np.array(o, float), np.array(e1, float), np.array(e2, float), mat, CLASS_IDS[cls]))

    def wall(self, start_xy: tuple[float, float], end_xy: tuple[float, float], z0: float, z1: float, mat: int,
             cls: str) -> None:
        """Vertical quad from start to end; visible from the right-hand side of the start→end direction."""
        self.quad((start_xy[0], start_xy[1], z0), (end_xy[0] - start_xy[0], end_xy[1] - start_xy[1], 0.0),
                  (0.0, 0.0, z1 - z0), mat, cls)

    def box(self, box_min: tuple[float, ...], size: tuple[float, ...], mat: int, cls: str) -> None:
        o, e1, e2 = box_faces(np.array(box_min), np.array(size), bottom=False)
        for i in range(len(o)):
            self.quad(tuple(o[i]), tuple(e1[i]), tuple(e2[i]), mat, cls)

    def quadset(self) -> QuadSet:
        q = self.quads
        return QuadSet(np.array([a[0] for a in q]), np.array([a[1] for a in q]), np.array([a[2] for a in q]),
                       np.array([a[3] for a in q], np.int32), np.array([a[4] for a in q], np.int32),
                       np.zeros(len(q), np.int32))


def _static_layout(b: _Builder, rng: np.random.Generator) -> None:
    asphalt = b.material(Material("asphalt", "asphalt", 2.0, 2.0))
    crosswalk = b.material(Material("crosswalk", "crosswalk", 2.0, 2.0))
    paving = b.material(Material("paving", "paving", 2.0, 2.0))
    curb = b.material(Material("curb", "paving", 0.6, 0.6, (0.9, 0.9, 0.9)))
    brick = b.material(Material("brick_facade", "brick_facade", 4.0, 3.5))
    brick_b = b.material(Material("brick_facade_b", "brick_facade", 4.0, 3.5, (0.8, 0.95, 1.1)))
    plaster = b.material(Material("plaster_facade", "plaster_facade", 5.0, 3.5))
    plain_wall = b.material(Material("plain_wall", "plain", 4.0, 4.0, (1.0, 0.98, 0.94)))
    kiosk = b.material(Material("plain_kiosk", "plain", 2.0, 2.0, (0.72, 0.78, 0.86)))
    foliage = b.material(Material("foliage", "foliage", 1.5, 1.5))
    hedge = b.material(Material("hedge", "foliage", 1.0, 1.0, (0.9, 1.05, 0.9)))
    bark = b.material(Material("bark", "bark", 0.6, 2.0))

    # Road (split around the crosswalk so that no two surfaces overlap), curbs, sidewalks.
    b.quad((-40.0, -5.0, 0.0), (37.5, 0.0, 0.0), (0.0, 10.0, 0.0), asphalt, "road")
    b.quad((-2.5, -5.0, 0.0), (5.0, 0.0, 0.0), (0.0, 10.0, 0.0), crosswalk, "crosswalk")
    b.quad((2.5, -5.0, 0.0), (37.5, 0.0, 0.0), (0.0, 10.0, 0.0), asphalt, "road")
    b.quad((-40.0, 5.0, 0.15), (80.0, 0.0, 0.0), (0.0, 4.0, 0.0), paving, "sidewalk")
    b.quad((-40.0, -9.0, 0.15), (80.0, 0.0, 0.0), (0.0, 4.0, 0.0), paving, "sidewalk")
    b.wall((-40.0, 5.0), (40.0, 5.0), 0.0, 0.15, curb, "sidewalk")
    b.wall((40.0, -5.0), (-40.0, -5.0), 0.0, 0.15, curb, "sidewalk")

    # North façades (facing -y), heights seeded; side walls where a taller building rises above its neighbour.
    segments = [(-40.0, -12.0, brick, "building"), (-12.0, 4.0, plaster, "building"),
                (4.0, 10.0, plain_wall, "plain_wall"), (10.0, 40.0, brick_b, "building")]
    heights = [float(h) for h in rng.uniform(10.0, 18.0, size=len(segments))]
    for (x0, x1, mat, cls), h in zip(segments, heights, strict=True):
        b.wall((x0, 9.0), (x1, 9.0), 0.15, 0.15 + h, mat, cls)
    for k in range(len(segments) - 1):
        x, h_l, h_r = segments[k][1], heights[k], heights[k + 1]
        mat, cls = (segments[k][2], segments[k][3]) if h_l > h_r else (segments[k + 1][2], segments[k + 1][3])
        if h_l > h_r:  # left one is taller: its side faces +x
            b.wall((x, 9.0), (x, 20.0), 0.15 + h_r, 0.15 + h_l, mat, cls)
        else:
            b.wall((x, 20.0), (x, 9.0), 0.15 + h_l, 0.15 + h_r, mat, cls)
    # South façades (facing +y) and the closing walls at both ends of the street.
    b.wall((40.0, -9.0), (0.0, -9.0), 0.15, 14.0, plaster, "building")
    b.wall((0.0, -9.0), (-40.0, -9.0), 0.15, 16.0, brick, "building")
    b.wall((40.0, 9.0), (40.0, -9.0), 0.0, 15.0, brick_b, "building")
    b.wall((-40.0, -9.0), (-40.0, 9.0), 0.0, 15.0, brick, "building")

    # Vegetation on the north sidewalk: hedges along the façade, trees near the curb; a textureless kiosk.
    x = -15.0
    while x < 15.0:
        length = float(rng.uniform(2.0, 4.0))
        if not (3.5 < x + length and x < 6.5):  # leave room for the kiosk
            b.box((x, 7.6, 0.15), (length, 1.0, float(rng.uniform(0.8, 1.3))), hedge, "vegetation")
        x += length + float(rng.uniform(1.0, 3.0))
    for tx in (-9.0, 1.0, 11.0):
        cx = tx + float(rng.uniform(-1.5, 1.5))
        b.box((cx - 0.15, 5.85, 0.15), (0.3, 0.3, 2.5), bark, "vegetation")
        w = float(rng.uniform(2.0, 2.8))
        b.box((cx - w / 2, 6.0 - w / 2, 2.5), (w, w, float(rng.uniform(1.6, 2.4))), foliage, "vegetation")
    b.box((4.5, 7.0, 0.15), (1.5, 1.2, 2.3), kiosk, "plain_wall")


def _cyclist_parts(b: _Builder, rng: np.random.Generator) -> tuple[BoxPart, ...]:
    paint = b.material(Material("bike_paint", "bike_paint", 1.2, 1.2, tuple(rng.uniform(0.7, 1.1, 3))))
    rubber = b.material(Material("tyre", "rubber", 0.7, 0.7))
    jersey = b.material(Material("jersey", "cloth_check", 0.5, 0.5, tuple(rng.uniform(0.6, 1.2, 3))))
    skin = b.material(Material("skin", "skin", 0.22, 0.26))
    z = np.zeros(3)
    return (BoxPart("rear_wheel", np.array([-0.85, -0.035, 0.0]), np.array([0.65, 0.07, 0.65]), rubber, z),
            BoxPart("front_wheel", np.array([0.2, -0.035, 0.0]), np.array([0.65, 0.07, 0.65]), rubber, z),
            BoxPart("frame", np.array([-0.5, -0.06, 0.4]), np.array([1.0, 0.12, 0.35]), paint, z),
            BoxPart("rider", np.array([-0.4, -0.2, 0.8]), np.array([0.45, 0.4, 0.7]), jersey, z),
            BoxPart("head", np.array([-0.3, -0.11, 1.5]), np.array([0.22, 0.22, 0.25]), skin, z))


def _walker_parts(b: _Builder, rng: np.random.Generator) -> tuple[BoxPart, ...]:
    shirt = b.material(Material("shirt", "cloth_check", 0.5, 0.5, tuple(rng.uniform(0.5, 1.25, 3))))
    jeans = b.material(Material("trousers", "cloth_denim", 0.4, 0.4, tuple(rng.uniform(0.7, 1.2, 3))))
    skin = b.material(Material("skin", "skin", 0.22, 0.25, tuple(rng.uniform(0.75, 1.05, 3))))
    z = np.zeros(3)
    return (BoxPart("torso", np.array([-0.12, -0.22, 0.9]), np.array([0.24, 0.44, 0.6]), shirt, z),
            BoxPart("head", np.array([-0.11, -0.11, 1.52]), np.array([0.22, 0.22, 0.25]), skin, z),
            BoxPart("left_leg", np.array([-0.07, -0.07, -0.9]), np.array([0.14, 0.14, 0.9]), jeans,
                    np.array([0.0, 0.11, 0.92]), 1.0),
            BoxPart("right_leg", np.array([-0.07, -0.07, -0.9]), np.array([0.14, 0.14, 0.9]), jeans,
                    np.array([0.0, -0.11, 0.92]), -1.0),
            BoxPart("left_arm", np.array([-0.05, -0.05, -0.62]), np.array([0.1, 0.1, 0.62]), shirt,
                    np.array([0.0, 0.28, 1.47]), -0.8),
            BoxPart("right_arm", np.array([-0.05, -0.05, -0.62]), np.array([0.1, 0.1, 0.62]), shirt,
                    np.array([0.0, -0.28, 1.47]), 0.8))


def build_scene(seed: int, duration_s: float, *, n_cyclists: int = 1, n_walkers: int = 1, mono: bool = False
                ) -> Scene:
    """The street for ``seed``: seeded building heights, vegetation, object colours, start poses and actions."""
    b = _Builder()
    _static_layout(b, np.random.default_rng([int(seed), 0x5CE]))
    rng_obj = np.random.default_rng([int(seed), 0x0B1])
    objects: list[DynamicObject] = []
    (xlo, xhi), (ylo, yhi) = DYNAMIC_REGION_XY_M
    kinds = ["cyclist"] * n_cyclists + ["walker"] * n_walkers
    for k, kind in enumerate(kinds):
        parts = _cyclist_parts(b, rng_obj) if kind == "cyclist" else _walker_parts(b, rng_obj)
        start = (float(rng_obj.uniform(xlo + 1.0, xhi - 1.0)), float(rng_obj.uniform(ylo + 0.5, yhi - 0.5)),
                 float(rng_obj.uniform(-np.pi, np.pi)))
        plan = plan_actions(np.random.default_rng([int(seed), 0xAC7, k]), kind, duration_s, start)
        cls = CLASS_IDS["cyclist"] if kind == "cyclist" else CLASS_IDS["pedestrian"]
        objects.append(DynamicObject(k + 1, cls, kind, parts, plan))
    faces = []
    for obj in objects:
        per_part = [box_faces(p.box_min_m, p.size_m, bottom=True) for p in obj.parts]
        faces.append(tuple(np.stack([f[i] for f in per_part]) for i in range(3)))
    return Scene(b.quadset(), tuple(objects), tuple(b.materials), build_texture_atlas(seed, mono),
                 tuple(faces))  # type: ignore[arg-type]
