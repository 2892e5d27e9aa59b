"""Procedural world of a synthetic drive: a triangle mesh with per-triangle semantic labels and materials.

Convention: the static mesh is in the segment-``local`` frame (see :mod:`.trajectory`), float64. Moving cars
are separate meshes in their own body frame (x forward, y left, z up, origin on the ground under the car's
centre) that follow the route (:class:`.trajectory.Mover`). Labels are Waymo LiDAR semantic classes
(18 road, 19 lane marker, 17 curb, 22 sidewalk, 21 walkable (lawns), 20 other ground, 1 car, 7 pedestrian,
8 sign, 10 pole, 14 building, 15 vegetation, 16 tree trunk); instance ids are > 0 for cars and pedestrians, 0
elsewhere. Triangle winding is not meaningful: shading flips normals towards the viewer.

The road and roadside are one watertight grid: a cross-section profile (lateral offset, height above the
road plane) swept along the route every 1.5 m, so lane markings (dashes 3 m long, 9 m gaps) are exact mesh
cells and the road surface lies exactly on the segment's road plane. Curbs, sidewalks and lawns are raised
by the curb height (10-20 cm, vertically). Everything is placed from a seeded ``numpy`` generator: the
same seed gives the same world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rp2build.synthetic.trajectory import Mover, Route, Suspension

# --- Waymo LiDAR semantic classes used here ------------------------------------------------------------------
CAR, PEDESTRIAN, SIGN, POLE, BUILDING, VEGETATION, TRUNK = 1, 7, 8, 10, 14, 15, 16
CURB, ROAD, LANE_MARKER, OTHER_GROUND, WALKABLE, SIDEWALK = 17, 18, 19, 20, 21, 22


class Mat:
    """Material ids (index into :data:`LIDAR_REFLECTIVITY` and the shaders of :mod:`.render`)."""

    ASPHALT, PAINT_WHITE, PAINT_YELLOW, CURB, SIDEWALK, GRASS, GRAVEL = 0, 1, 2, 3, 4, 5, 6
    CAR_PAINT, CAR_GLASS, TIRE, FACADE, ROOF, METAL, BARK, LEAVES, CLOTH, SIGN, LAMP = range(7, 18)
    COUNT = 18


#: Base LiDAR intensity of each material (0..1, retro-reflective signs and paint high).
LIDAR_REFLECTIVITY = np.array(
    [0.07, 0.55, 0.45, 0.16, 0.20, 0.12, 0.14, 0.25, 0.04, 0.03, 0.17, 0.12, 0.30, 0.10, 0.13, 0.15, 0.95, 0.40]
)
#: Probability that a LiDAR pulse on the material gives no return (glass mostly transmits).
LIDAR_DROPOUT = np.zeros(Mat.COUNT)
LIDAR_DROPOUT[Mat.CAR_GLASS] = 0.35
LIDAR_DROPOUT[Mat.TIRE] = 0.05

#: Spacing of the road grid along the route, metres (lane dashes are whole cells).
ROAD_STEP_M = 1.5
_DASH_CELLS, _GAP_CELLS = 2, 6  # 3 m dash, 9 m gap


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh with per-triangle attributes.

    Attributes:
        vertices: (V, 3) float64 metres, in the mesh's frame (``local`` or a body frame).
        triangles: (T, 3) int32 vertex indices.
        labels: (T,) int8 Waymo semantic class.
        instances: (T,) int32 instance id (0 = none).
        materials: (T,) uint8 :class:`Mat` id.
        colors: (T, 3) float32 linear albedo 0..1.
        tex_origin: (T, 3) float64 origin of the object's texture coordinates (a building corner at ground
            level, a car's origin), in the mesh's frame.
        tex_u: (T, 3) float32 the object's horizontal reference axis (facade direction, car forward).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    materials: np.ndarray
    colors: np.ndarray
    tex_origin: np.ndarray
    tex_u: np.ndarray

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def normals(self) -> np.ndarray:
        """(T, 3) float64 unit geometric normals (winding order)."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(norm > 0, norm, 1.0)


class MeshBuilder:
    """Accumulates primitives with their attributes; :meth:`build` gives a :class:`Mesh`."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._attrs: list[tuple] = []
        self._count = 0

    def add(self, vertices, triangles, *, label, material, color, instance=0, tex_origin=(0, 0, 0),
            tex_u=(1, 0, 0)) -> None:  # fmt: skip
        """Add triangles; ``label``/``material`` are scalars or (T,) arrays, ``color`` (3,) or (T, 3)."""
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        t = np.asarray(triangles, np.int64).reshape(-1, 3)
        n = t.shape[0]
        self._v.append(v)
        self._t.append(t + self._count)
        self._count += v.shape[0]
        self._attrs.append((
            np.broadcast_to(np.asarray(label, np.int8), (n,)),
            np.broadcast_to(np.asarray(instance, np.int32), (n,)),
            np.broadcast_to(np.asarray(material, np.uint8), (n,)),
            np.broadcast_to(np.asarray(color, np.float32), (n, 3)),
            np.broadcast_to(np.asarray(tex_origin, np.float64), (n, 3)),
            np.broadcast_to(np.asarray(tex_u, np.float32), (n, 3)),
        ))  # fmt: skip

    def add_hexahedron(self, corners: np.ndarray, **attrs) -> None:
        """Add a closed 6-faced solid from its 8 corners (4 bottom then 4 top, same order around)."""
        self.add(corners, _HEX_TRIANGLES, **attrs)

    def add_prism(self, frame: np.ndarray, radius: float, z0: float, z1: float, sides: int = 8, **attrs) -> None:
        """A closed ``sides``-gon prism around the frame's z axis from z0 to z1 (frame coordinates)."""
        a = np.arange(sides) * 2 * np.pi / sides
        ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
        bottom = np.column_stack([ring, np.full(sides, z0)])
        top = np.column_stack([ring, np.full(sides, z1)])
        verts = np.vstack([bottom, top, [[0, 0, z0], [0, 0, z1]]])
        i = np.arange(sides)
        j = (i + 1) % sides
        tris = np.concatenate([
            np.stack([i, j, sides + j], -1), np.stack([i, sides + j, sides + i], -1),
            np.stack([np.full(sides, 2 * sides), j, i], -1), np.stack([np.full(sides, 2 * sides + 1), sides + i,
                                                                         sides + j], -1),
        ])  # fmt: skip
        self.add(_apply(frame, verts), tris, **attrs)

    def add_ellipsoid(self, frame: np.ndarray, center, radii, rng: np.random.Generator, jitter=0.12,
                      **attrs) -> None:  # fmt: skip
        """A jittered icosphere (80 triangles) with semi-axes ``radii`` at ``center`` (frame coordinates)."""
        verts, tris = _ICOSPHERE
        bumps = 1.0 + jitter * rng.uniform(-1.0, 1.0, size=(verts.shape[0], 1))
        pts = verts * bumps * np.asarray(radii, np.float64) + np.asarray(center, np.float64)
        self.add(_apply(frame, pts), tris, **attrs)

    def add_grid(self, points: np.ndarray, labels: np.ndarray, materials: np.ndarray, colors: np.ndarray) -> None:
        """A grid of quads from points (S, K, 3); per-cell labels/materials (S-1, K-1), colors (S-1, K-1, 3)."""
        s, k = points.shape[:2]
        idx = np.arange(s * k).reshape(s, k)
        a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        tris = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=-2).reshape(-1, 3)
        lab = np.concatenate([labels[..., None], labels[..., None]], -1).reshape(-1)
        mat = np.concatenate([materials[..., None], materials[..., None]], -1).reshape(-1)
        col = np.concatenate([colors[..., None, :], colors[..., None, :]], -2).reshape(-1, 3)
        self.add(points.reshape(-1, 3), tris, label=lab, material=mat, color=col)

    def build(self) -> Mesh:
        if not self._t:
            raise ValueError("empty mesh")
        cols = list(zip(*self._attrs, strict=True))
        return Mesh(
            vertices=np.vstack(self._v),
            triangles=np.vstack(self._t).astype(np.int32),
            labels=np.concatenate(cols[0]).astype(np.int8),
            instances=np.concatenate(cols[1]).astype(np.int32),
            materials=np.concatenate(cols[2]).astype(np.uint8),
            colors=np.vstack(cols[3]).astype(np.float32),
            tex_origin=np.vstack(cols[4]).astype(np.float64),
            tex_u=np.vstack(cols[5]).astype(np.float32),
        )


_HEX_TRIANGLES = np.array([
    [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7],  # bottom, top
    [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
])  # fmt: skip


def _apply(frame: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.asarray(pts, np.float64) @ frame[:3, :3].T + frame[:3, 3]


def _box_corners(x0, x1, y0, y1, z0, z1, top_x=None, top_y=None) -> np.ndarray:
    """8 corners of an axis-aligned box (or a frustum with a top rectangle ``top_x`` x ``top_y``)."""
    tx0, tx1 = top_x if top_x is not None else (x0, x1)
    ty0, ty1 = top_y if top_y is not None else (y0, y1)
    return np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                     [tx0, ty0, z1], [tx1, ty0, z1], [tx1, ty1, z1], [tx0, ty1, z1]], np.float64)  # fmt: skip


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], np.float64)  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    mid: dict[tuple[int, int], int] = {}

    def midpoint(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


_ICOSPHERE = _icosphere()


# --- layout ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Road cross-section and roadside of one segment.

    Attributes:
        kind: ``city``, ``suburb`` or ``highway`` (from speed, location and pedestrians; see ``config``).
        lanes_right, lanes_left: travel lanes in the ego direction (right of the centre line) and oncoming.
        lane_width_m: width of a travel lane.
        right_extra_m, left_extra_m: parking lane or shoulder outside the travel lanes.
        curb_height_m: height of curbs, sidewalks and lawns above the road (10-20 cm).
        sidewalk_width_m: sidewalk width (0 on highways).
        verge_width_m: lawn strip between curb and sidewalk (suburb) or gravel strip (highway).
        parking: whether cars park along the curbs.
    """

    kind: str
    lanes_right: int
    lanes_left: int
    lane_width_m: float
    right_extra_m: float
    left_extra_m: float
    curb_height_m: float
    sidewalk_width_m: float
    verge_width_m: float
    parking: bool

    def half_width_m(self, side: int) -> float:
        """Distance from the centre line to the curb on the left (+1) or right (-1) side."""
        lanes, extra = (self.lanes_left, self.left_extra_m) if side > 0 else (self.lanes_right, self.right_extra_m)
        return lanes * self.lane_width_m + extra

    def lane_center_m(self, side: int, index: int) -> float:
        """Signed lateral offset of lane ``index`` (0 = next to the centre line) on a side."""
        return side * (index + 0.5) * self.lane_width_m


def make_layout(kind: str, rng: np.random.Generator) -> Layout:
    """A random cross-section of the given kind."""
    if kind == "highway":
        return Layout(kind, 3, 3, float(rng.uniform(3.6, 3.8)), 3.0, 1.2, float(rng.uniform(0.10, 0.14)), 0.0,
                      float(rng.uniform(2.0, 3.0)), False)  # fmt: skip
    if kind == "city":
        return Layout(kind, 2, 2, float(rng.uniform(3.2, 3.5)), 2.4, 2.4, float(rng.uniform(0.14, 0.20)),
                      float(rng.uniform(3.5, 5.0)), 0.0, True)  # fmt: skip
    return Layout(kind, 1, 1, float(rng.uniform(3.4, 3.7)), 2.4, 2.4, float(rng.uniform(0.12, 0.18)),
                  float(rng.uniform(1.4, 1.8)), float(rng.uniform(1.2, 2.2)), True)  # fmt: skip


@dataclass(frozen=True)
class DynamicObject:
    """A moving car: its mesh in its body frame and how it moves."""

    mesh: Mesh
    mover: Mover
    instance: int
    length_m: float


@dataclass(frozen=True)
class World:
    """Everything the sensors see.

    Attributes:
        route: centre line and road plane.
        layout: cross-section.
        static: the static mesh in ``local``.
        dynamic: moving cars.
        lamps_local: (L, 3) street-lamp positions in ``local`` (night lighting).
        parked_cars_local: (P, 3) centres of parked cars (object counts of ``stats``).
        s_range_m: (s_min, s_max) extent of the road grid along the route.
    """

    route: Route
    layout: Layout
    static: Mesh
    dynamic: tuple[DynamicObject, ...]
    lamps_local: np.ndarray
    parked_cars_local: np.ndarray
    s_range_m: tuple[float, float]
    pedestrians_local: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


_CAR_COLORS = np.array([
    [0.70, 0.70, 0.72], [0.05, 0.05, 0.06], [0.45, 0.46, 0.48], [0.50, 0.04, 0.03], [0.04, 0.09, 0.30],
    [0.80, 0.80, 0.78], [0.20, 0.22, 0.25], [0.10, 0.25, 0.12], [0.60, 0.45, 0.25], [0.02, 0.15, 0.35],
])  # fmt: skip
_FACADE_COLORS = np.array([
    [0.42, 0.20, 0.14], [0.55, 0.48, 0.38], [0.60, 0.58, 0.55], [0.35, 0.36, 0.38], [0.70, 0.65, 0.55],
    [0.25, 0.30, 0.35], [0.50, 0.35, 0.25], [0.75, 0.74, 0.70],
])  # fmt: skip
_CLOTH_COLORS = np.array([[0.05, 0.05, 0.08], [0.25, 0.05, 0.05], [0.10, 0.15, 0.35], [0.40, 0.38, 0.30],
                          [0.55, 0.55, 0.55], [0.10, 0.25, 0.10]])  # fmt: skip


def car_mesh(rng: np.random.Generator, instance: int) -> tuple[Mesh, float]:
    """A car in its body frame (x forward, origin on the ground under its centre): body, cabin, wheels."""
    b = MeshBuilder()
    style = rng.choice(3, p=[0.55, 0.35, 0.10])  # sedan, SUV, van
    length = float(rng.uniform(4.2, 4.9)) if style < 2 else float(rng.uniform(4.8, 5.3))
    width = float(rng.uniform(1.75, 1.95))
    color = _CAR_COLORS[rng.integers(len(_CAR_COLORS))] * float(rng.uniform(0.85, 1.1))
    hx, hy = length / 2, width / 2
    body_top = 0.92 if style == 0 else 1.0
    attrs = dict(label=CAR, instance=instance, tex_origin=(0.0, 0.0, 0.0), tex_u=(1.0, 0.0, 0.0))
    b.add_hexahedron(
        _box_corners(-hx, hx, -hy, hy, 0.28, body_top, top_x=(-hx + 0.12, hx - 0.2), top_y=(-hy + 0.05, hy - 0.05)),
        material=Mat.CAR_PAINT,
        color=color,
        **attrs,
    )
    if style == 2:
        cab = _box_corners(
            -hx + 0.15,
            hx - 0.9,
            -hy + 0.06,
            hy - 0.06,
            body_top,
            2.0,
            top_x=(-hx + 0.2, hx - 1.35),
            top_y=(-hy + 0.12, hy - 0.12),
        )
    else:
        roof = 1.45 if style == 0 else float(rng.uniform(1.65, 1.8))
        rear = -hx + (0.55 if style == 0 else 0.25)
        cab = _box_corners(
            rear,
            hx - 1.25,
            -hy + 0.08,
            hy - 0.08,
            body_top,
            roof,
            top_x=(rear + (0.4 if style == 0 else 0.12), hx - 1.95),
            top_y=(-hy + 0.2, hy - 0.2),
        )
    b.add_hexahedron(cab, material=Mat.CAR_GLASS, color=color, **attrs)
    wheel_frame = np.eye(4)
    wheel_frame[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # prism axis along body y
    for wx in (-hx + 0.85, hx - 0.9):
        for side in (-1.0, 1.0):
            f = wheel_frame.copy()
            f[:3, 3] = (wx, side * (hy - 0.12), 0.33)
            b.add_prism(f, 0.33, -0.11, 0.11, sides=10, material=Mat.TIRE, color=(0.03, 0.03, 0.03), **attrs)
    return b.build(), length


def _pedestrian(b: MeshBuilder, frame: np.ndarray, rng: np.random.Generator, instance: int) -> None:
    h = float(rng.uniform(0.9, 1.1))
    cloth = _CLOTH_COLORS[rng.integers(len(_CLOTH_COLORS))]
    shirt = _CLOTH_COLORS[rng.integers(len(_CLOTH_COLORS))]
    attrs = dict(label=PEDESTRIAN, instance=instance, material=Mat.CLOTH, tex_origin=frame[:3, 3],
                 tex_u=frame[:3, 0])  # fmt: skip
    b.add_hexahedron(_apply(frame, _box_corners(-0.12, 0.12, -0.18, 0.18, -0.1, 0.85 * h)), color=cloth, **attrs)
    b.add_hexahedron(_apply(frame, _box_corners(-0.14, 0.14, -0.23, 0.23, 0.85 * h, 1.45 * h,
                                                top_y=(-0.2, 0.2))), color=shirt, **attrs)  # fmt: skip
    b.add_hexahedron(_apply(frame, _box_corners(-0.1, 0.1, -0.09, 0.09, 1.48 * h, 1.72 * h)),
                     color=(0.55, 0.40, 0.30), **attrs)  # fmt: skip


def _tree(b: MeshBuilder, frame: np.ndarray, rng: np.random.Generator, scale: float = 1.0) -> None:
    trunk_h = float(rng.uniform(2.2, 3.4)) * scale
    r = float(rng.uniform(0.12, 0.22)) * scale
    origin = frame[:3, 3]
    b.add_prism(frame, r, -0.3, trunk_h + 0.8, sides=7, label=TRUNK, material=Mat.BARK,
                color=np.array([0.16, 0.11, 0.07]) * rng.uniform(0.8, 1.2), tex_origin=origin)  # fmt: skip
    crown = float(rng.uniform(1.6, 2.8)) * scale
    green = np.array([0.06, 0.14, 0.04]) * rng.uniform(0.7, 1.3) + np.array([0.02, 0.0, 0.0]) * rng.uniform()
    for k in range(int(rng.integers(1, 4))):
        off = rng.uniform(-0.5, 0.5, size=3) * crown * (k > 0)
        rad = crown * rng.uniform(0.75, 1.0) * np.array([1.0, 1.0, rng.uniform(0.8, 1.15)])
        b.add_ellipsoid(frame, (off[0], off[1], trunk_h + crown * 0.75 + off[2] * 0.5), rad, rng, label=VEGETATION,
                        material=Mat.LEAVES, color=green, tex_origin=origin)  # fmt: skip


def _street_light(b: MeshBuilder, frame: np.ndarray, toward_road: float, rng: np.random.Generator) -> np.ndarray:
    """A light pole at ``frame`` with an arm reaching ``toward_road`` (+1 = frame +y); returns the lamp position."""
    h = float(rng.uniform(7.0, 8.5))
    grey = np.array([0.32, 0.33, 0.34])
    b.add_prism(frame, 0.11, -0.3, h, sides=8, label=POLE, material=Mat.METAL, color=grey)
    arm = _box_corners(-0.06, 0.06, 0.0, 1.8, h - 0.15, h)
    arm[:, 1] *= toward_road
    b.add_hexahedron(_apply(frame, arm), label=POLE, material=Mat.METAL, color=grey)
    lamp = _box_corners(-0.18, 0.18, 1.45, 2.05, h - 0.3, h - 0.1)
    lamp[:, 1] *= toward_road
    b.add_hexahedron(_apply(frame, lamp), label=POLE, material=Mat.LAMP, color=(0.8, 0.8, 0.75))
    return _apply(frame, np.array([[0.0, 1.75 * toward_road, h - 0.35]]))[0]


def _sign(b: MeshBuilder, frame: np.ndarray, rng: np.random.Generator) -> None:
    h = float(rng.uniform(2.0, 2.6))
    b.add_prism(frame, 0.04, -0.3, h + 0.3, sides=6, label=POLE, material=Mat.METAL, color=(0.4, 0.4, 0.42))
    w = float(rng.uniform(0.6, 0.9))
    color = [(0.05, 0.30, 0.10), (0.60, 0.05, 0.04), (0.05, 0.12, 0.45), (0.75, 0.65, 0.05)][rng.integers(4)]
    plate = _box_corners(-0.07, -0.04, -w / 2, w / 2, h, h + w)
    b.add_hexahedron(_apply(frame, plate), label=SIGN, material=Mat.SIGN, color=color, tex_origin=frame[:3, 3])


def _building(b: MeshBuilder, route: Route, s_c: float, lat_inner: float, side: int, width: float, depth: float,
              height: float, base_h: float, color, roof: str) -> None:  # fmt: skip
    """A building whose road-facing wall is at ``lat_inner`` (absolute lateral offset) on ``side``."""
    lat_c = side * (lat_inner + depth / 2)
    frame = route.frames_upright(np.array([s_c]), np.array([lat_c]), base_h)[0]
    g = route.plane
    drop = 0.3 + (abs(g.grad_x) + abs(g.grad_y)) * (width + depth)
    corners = _box_corners(-width / 2, width / 2, -depth / 2, depth / 2, -drop, height)
    corner_world = _apply(frame, np.array([[-width / 2, -side * depth / 2, 0.0]]))[0]
    attrs = dict(label=BUILDING, tex_origin=corner_world, tex_u=frame[:3, 0])
    b.add_hexahedron(_apply(frame, corners), material=Mat.FACADE, color=color, **attrs)
    if roof == "gable":
        rise = float(min(depth, width) * 0.3)
        v = np.array([[-width / 2, -depth / 2, height], [width / 2, -depth / 2, height], [width / 2, depth / 2, height],
                      [-width / 2, depth / 2, height], [-width / 2, 0.0, height + rise],
                      [width / 2, 0.0, height + rise]])  # fmt: skip
        slopes = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2]])
        gables = np.array([[0, 4, 3], [1, 2, 5]])
        b.add(_apply(frame, v), slopes, material=Mat.ROOF, color=(0.30, 0.12, 0.08), **attrs)
        b.add(_apply(frame, v), gables, material=Mat.FACADE, color=color, **attrs)


# --- the world -------------------------------------------------------------------------------------------------


def _road_profile(layout: Layout, rng: np.random.Generator, far_m: float):
    """Cross-section from the far right to the far left: points (lateral, height) and per-segment kinds.

    Returns:
        lateral (K,), height (K,), and per segment (K-1): label, material, dashed (bool), albedo (K-1, 3).
    """
    lw = layout.lane_width_m
    pts: list[tuple[float, float]] = []
    segs: list[tuple[int, int, bool]] = []

    def half(side: int) -> tuple[list[tuple[float, float]], list[tuple[int, int, bool]]]:
        p: list[tuple[float, float]] = [(0.0, 0.0)]
        s: list[tuple[int, int, bool]] = []

        def to(lat: float, h: float, label: int, mat: int, dashed: bool = False) -> None:
            p.append((lat, h))
            s.append((label, mat, dashed))

        lanes = layout.lanes_left if side > 0 else layout.lanes_right
        to(0.05, 0, ROAD, Mat.ASPHALT)
        to(0.15, 0, LANE_MARKER, Mat.PAINT_YELLOW)
        for k in range(1, lanes):
            to(k * lw - 0.075, 0, ROAD, Mat.ASPHALT)
            to(k * lw + 0.075, 0, LANE_MARKER, Mat.PAINT_WHITE, True)
        edge = layout.half_width_m(side)
        to(lanes * lw - 0.075, 0, ROAD, Mat.ASPHALT)
        to(lanes * lw + 0.075, 0, LANE_MARKER, Mat.PAINT_WHITE)
        to(edge, 0, ROAD, Mat.ASPHALT)
        hc = layout.curb_height_m
        to(edge, hc, CURB, Mat.CURB)
        to(edge + 0.25, hc, CURB, Mat.CURB)
        x = edge + 0.25
        if layout.kind == "highway":
            to(x + layout.verge_width_m, hc, OTHER_GROUND, Mat.GRAVEL)
            far_label, far_mat = OTHER_GROUND, Mat.GRASS
        elif layout.kind == "city":
            to(x + layout.sidewalk_width_m, hc, SIDEWALK, Mat.SIDEWALK)
            far_label, far_mat = SIDEWALK, Mat.SIDEWALK
        else:
            to(x + layout.verge_width_m, hc, WALKABLE, Mat.GRASS)
            to(x + layout.verge_width_m + layout.sidewalk_width_m, hc, SIDEWALK, Mat.SIDEWALK)
            far_label, far_mat = WALKABLE, Mat.GRASS
        # The far ground in cells that grow with the distance (compact triangles keep the BVH fast).
        lat, step = p[-1][0], 3.0
        while lat + step < far_m:
            lat += step
            to(lat, hc, far_label, far_mat)
            step = min(step * 1.4, 20.0)
        to(far_m, hc, far_label, far_mat)
        return p, s

    right_p, right_s = half(-1)
    left_p, left_s = half(+1)
    # right half reversed (from the far right towards the centre), then the left half outwards
    for lat, h in reversed(right_p[1:]):
        pts.append((-lat, h))
    segs.extend(reversed(right_s))
    pts.append((0.0, 0.0))
    for lat, h in left_p[1:]:
        pts.append((lat, h))
    segs.extend(left_s)
    lateral = np.array([p[0] for p in pts])
    height = np.array([p[1] for p in pts])
    labels = np.array([s[0] for s in segs], np.int8)
    mats = np.array([s[1] for s in segs], np.uint8)
    dashed = np.array([s[2] for s in segs])
    base = {Mat.ASPHALT: (0.11, 0.11, 0.115), Mat.PAINT_WHITE: (0.75, 0.75, 0.72), Mat.PAINT_YELLOW: (0.70, 0.52, 0.10),
            Mat.CURB: (0.42, 0.41, 0.39), Mat.SIDEWALK: (0.36, 0.35, 0.33), Mat.GRASS: (0.07, 0.13, 0.04),
            Mat.GRAVEL: (0.24, 0.22, 0.19)}  # fmt: skip
    albedo = np.array([base[int(m)] for m in mats]) * rng.uniform(0.9, 1.1)
    return lateral, height, labels, mats, dashed, albedo


def build_world(route: Route, layout: Layout, s_range_m: tuple[float, float], ego: Mover, moving_cars: int,
                pedestrians: int, rng: np.random.Generator) -> World:  # fmt: skip
    """Build the static mesh and the moving cars along ``s_range_m`` of the route.

    Args:
        route: centre line and plane.
        layout: cross-section.
        s_range_m: arc-length range the road grid covers (multiples of :data:`ROAD_STEP_M` are used).
        ego: the ego car's motion (moving cars are placed relative to it).
        moving_cars: number of other cars driving along the road.
        pedestrians: typical number of pedestrians within ~40 m (placed on sidewalks, static).
        rng: the segment's generator (consumed in a fixed order).
    """
    b = MeshBuilder()
    far = 120.0
    s0 = np.floor(s_range_m[0] / ROAD_STEP_M) * ROAD_STEP_M
    s1 = np.ceil(s_range_m[1] / ROAD_STEP_M) * ROAD_STEP_M
    s_grid = np.arange(s0, s1 + 0.5 * ROAD_STEP_M, ROAD_STEP_M)
    lateral, height, labels, mats, dashed, albedo = _road_profile(layout, rng, far)
    pts = route.point(s_grid[:, None], lateral[None, :], height[None, :])
    rows = np.arange(len(s_grid) - 1)
    phase = int(rng.integers(_DASH_CELLS + _GAP_CELLS))
    gap = ((rows + phase) % (_DASH_CELLS + _GAP_CELLS)) >= _DASH_CELLS
    cell_labels = np.broadcast_to(labels, (len(rows), len(labels))).copy()
    cell_mats = np.broadcast_to(mats, (len(rows), len(mats))).copy()
    off = gap[:, None] & dashed[None, :]
    cell_labels[off] = ROAD
    cell_mats[off] = Mat.ASPHALT
    cell_colors = np.broadcast_to(albedo, (len(rows),) + albedo.shape).copy()
    cell_colors[off] = albedo[np.flatnonzero(~dashed & (mats == Mat.ASPHALT))[0]]
    b.add_grid(pts, cell_labels, cell_mats, cell_colors)

    # A ground plane below everything (8 km, 8 x 8 cells), so that rays below the horizon always hit something.
    c = route.point(np.array([(s0 + s1) / 2]), 0.0, 0.0)[0]
    g = np.linspace(-4000.0, 4000.0, 9)
    gx, gy = np.meshgrid(g + c[0], g + c[1], indexing="ij")
    ground = np.stack([gx, gy, route.plane.z_at(gx, gy) - 0.6], axis=-1)
    cells = np.zeros((8, 8), np.int8)
    b.add_grid(ground, cells + OTHER_GROUND, (cells + Mat.GRASS).astype(np.uint8),
               np.broadcast_to(np.array([0.07, 0.11, 0.04]), (8, 8, 3)))  # fmt: skip

    lamps: list[np.ndarray] = []
    parked: list[np.ndarray] = []
    peds: list[np.ndarray] = []
    instance = 1
    hc = layout.curb_height_m
    for side in (-1, 1):
        edge = layout.half_width_m(side) + 0.25  # outer edge of the curb
        # buildings
        if layout.kind == "city":
            line = edge + layout.sidewalk_width_m + rng.uniform(0.0, 1.0)
            widths, gaps, depths, heights = (8, 25), (0.0, 4.0), (12, 25), (8, 35)
        elif layout.kind == "suburb":
            line = edge + layout.verge_width_m + layout.sidewalk_width_m + rng.uniform(6.0, 12.0)
            widths, gaps, depths, heights = (9, 16), (8, 20), (9, 14), (3.2, 6.0)
        else:
            line = edge + layout.verge_width_m + rng.uniform(25.0, 45.0)
            widths, gaps, depths, heights = (25, 60), (20, 80), (20, 40), (6, 12)
        s = s0 + rng.uniform(0, 10)
        while s < s1:
            w = rng.uniform(*widths)
            setback = rng.uniform(0.0, 1.5) if layout.kind == "city" else rng.uniform(0.0, 4.0)
            color = _FACADE_COLORS[rng.integers(len(_FACADE_COLORS))] * rng.uniform(0.85, 1.15)
            roof = "gable" if layout.kind == "suburb" else "flat"
            _building(b, route, s + w / 2, line + setback, side, w, rng.uniform(*depths), rng.uniform(*heights), hc,
                      color, roof)  # fmt: skip
            s += w + rng.uniform(*gaps)
        # street lights
        spacing = {"city": 30.0, "suburb": 40.0, "highway": 50.0}[layout.kind]
        s = s0 + rng.uniform(0, spacing)
        while s < s1:
            if layout.kind != "highway" or side < 0:
                f = route.frames_upright(np.array([s]), np.array([side * (edge + 0.5)]), hc)[0]
                lamps.append(_street_light(b, f, -float(side), rng))
            s += spacing * rng.uniform(0.9, 1.1)
        # signs
        s = s0 + rng.uniform(10, 60)
        while s < s1:
            f = route.frames_upright(np.array([s]), np.array([side * (edge + 0.35)]), hc)[0]
            if side > 0:
                f[:3, :2] *= -1.0  # plate faces oncoming traffic
            _sign(b, f, rng)
            s += rng.uniform(50, 120)
        # trees
        if layout.kind == "city":
            tree_lat, tree_gap, tree_p = (edge + 1.0, edge + 1.0), (12, 25), 0.6
        elif layout.kind == "suburb":
            tree_lat, tree_gap, tree_p = (edge + 0.5, edge + layout.verge_width_m - 0.4), (8, 16), 0.8
        else:
            verge = edge + layout.verge_width_m
            tree_lat, tree_gap, tree_p = (verge + 4, verge + 30), (6, 15), 0.6
        s = s0 + rng.uniform(0, 10)
        while s < s1:
            if rng.uniform() < tree_p:
                f = route.frames_upright(np.array([s]), np.array([side * rng.uniform(*tree_lat)]), hc)[0]
                _tree(b, f, rng, scale=float(rng.uniform(0.8, 1.3)))
            s += rng.uniform(*tree_gap)
        if layout.kind == "suburb":  # trees in the front yards
            s = s0 + rng.uniform(0, 10)
            while s < s1:
                lat = edge + layout.verge_width_m + layout.sidewalk_width_m + rng.uniform(2.0, 5.0)
                f = route.frames_upright(np.array([s]), np.array([side * lat]), hc)[0]
                _tree(b, f, rng, scale=float(rng.uniform(0.9, 1.5)))
                s += rng.uniform(12, 30)
        # parked cars
        if layout.parking:
            extra = layout.left_extra_m if side > 0 else layout.right_extra_m
            lat = side * (layout.half_width_m(side) - extra / 2 + 0.1)
            occupancy = 0.7 if layout.kind == "city" else 0.35
            s = s0 + rng.uniform(0, 6)
            while s < s1:
                if rng.uniform() < occupancy:
                    mesh, length = car_mesh(rng, instance)
                    f = route.frames_on_plane(np.array([s]), np.array([lat + rng.uniform(-0.15, 0.15)]))[0]
                    if side > 0:
                        f[:3, :2] *= -1.0
                    yaw = rng.uniform(-0.04, 0.04)
                    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                    f[:3, :3] = f[:3, :3] @ rz
                    b.add(_apply(f, mesh.vertices), mesh.triangles, label=mesh.labels, material=mesh.materials,
                          color=mesh.colors, instance=instance, tex_origin=f[:3, 3],
                          tex_u=f[:3, 0])  # fmt: skip
                    parked.append(f[:3, 3].copy())
                    instance += 1
                    s += length + rng.uniform(1.0, 3.0)
                else:
                    s += rng.uniform(5.0, 7.0)
        # pedestrians (static) on the sidewalk
        if pedestrians > 0 and layout.sidewalk_width_m > 0:
            per_m = pedestrians / 160.0  # both sides, about 40 m visible ahead and behind
            count = rng.poisson(per_m * (s1 - s0))
            walk0 = edge + (layout.verge_width_m if layout.kind == "suburb" else 0.0)
            for s_p in np.sort(rng.uniform(s0, s1, size=count)):
                lat = side * (walk0 + rng.uniform(0.4, layout.sidewalk_width_m - 0.4))
                f = route.frames_upright(np.array([s_p]), np.array([lat]), hc)[0]
                yaw = rng.uniform(-np.pi, np.pi)
                rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                f[:3, :3] = f[:3, :3] @ rz
                _pedestrian(b, f, rng, instance)
                peds.append(f[:3, 3].copy())
                instance += 1

    dynamic = []
    for k in range(moving_cars):
        mesh, length = car_mesh(rng, instance)
        if k == 0:  # leading car in the ego lane
            lat, ahead, facing_back = ego.lateral_m, rng.uniform(14.0, 28.0), False
            speed = ego.speed_mps * rng.uniform(0.97, 1.05)
        elif k == 1 and layout.lanes_right > 1:  # the neighbouring lane, same direction
            lane = int(round(abs(ego.lateral_m) / layout.lane_width_m - 0.5))
            other = lane - 1 if lane > 0 else lane + 1
            lat, ahead, facing_back = layout.lane_center_m(-1, other), rng.uniform(6.0, 40.0), False
            speed = ego.speed_mps * rng.uniform(0.9, 1.1)
        else:  # oncoming traffic
            lane = int(rng.integers(layout.lanes_left))
            lat, ahead, facing_back = layout.lane_center_m(+1, lane), rng.uniform(20.0, 120.0), True
            speed = -max(ego.speed_mps, 8.0) * rng.uniform(0.8, 1.1)
        if ego.speed_mps == 0.0 and not facing_back:
            speed = 0.0
        susp = Suspension(
            pitch_amp_rad=0.003 * (speed != 0.0),
            roll_amp_rad=0.002 * (speed != 0.0),
            pitch_phase_rad=float(rng.uniform(0, 6.28)),
            roll_phase_rad=float(rng.uniform(0, 6.28)),
        )
        mover = Mover(route, ego.s0_m + ahead, speed, lat, facing_back, susp)
        dynamic.append(DynamicObject(mesh, mover, instance, length))
        instance += 1

    return World(
        route=route,
        layout=layout,
        static=b.build(),
        dynamic=tuple(dynamic),
        lamps_local=np.array(lamps).reshape(-1, 3),
        parked_cars_local=np.array(parked).reshape(-1, 3),
        s_range_m=(float(s0), float(s1)),
        pedestrians_local=np.array(peds).reshape(-1, 3),
    )
