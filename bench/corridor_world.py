"""A corridor world and a camera walking through it: videos with a known path.

The corridor follows a polyline of waypoints on the ground (metres; x east, y north,
as the building graph's coordinates), ``width`` wide, with textured walls on both
sides and at both ends (``bench.textures.place_texture`` tiles, one seed per
metre-and-a-half), a plain floor and ceiling. A pinhole camera at eye height renders
each frame by casting a ray per pixel onto every wall plane and keeping the nearest
hit (a z-buffer), sampling the wall's texture there (``cv2.remap``).

A walk is a timeline: walking along the corridor at ``speed``, facing the way they
walk (the heading eases through each corner over ``turn_m`` metres a right angle, and
the path follows the heading, rounding the corner), optional stops where the
walker looks around, hand shake (small random rotations and a step bounce) and
exposure changes. ``Walk`` knows the truth at every time: position, heading, the arc
length walked, and which places (points along the corridor) the walker is at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from bench.textures import place_texture

__all__ = ["Corridor", "Stop", "Walk", "Place", "render_walk"]

EYE_HEIGHT_M = 1.5
WALL_HEIGHT_M = 2.6
PIXELS_PER_M = 160
TILE_M = 1.5


@dataclass(frozen=True)
class Place:
    """A named point ``at_m`` metres along the corridor's centre line."""

    tag: str
    at_m: float


@dataclass(frozen=True)
class Stop:
    """At ``at_m`` the walker stands ``duration_s`` seconds, looking ``look_degrees``
    left, then as far right, then ahead again."""

    at_m: float
    duration_s: float = 6.0
    look_degrees: float = 60.0


class Corridor:
    """Walls of a corridor around ``waypoints`` ((k, 2) metres), ``width`` metres wide."""

    def __init__(self, waypoints: list[tuple[float, float]], width: float = 2.0, seed: int = 0) -> None:
        self.waypoints = np.asarray(waypoints, np.float64)
        self.width = width
        directions = np.diff(self.waypoints, axis=0)
        self.lengths = np.linalg.norm(directions, axis=1)
        self.directions = directions / self.lengths[:, None]
        self.cumulative = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.walls: list[tuple[np.ndarray, np.ndarray, float, np.ndarray]] = []
        left, right = self._offset(+width / 2), self._offset(-width / 2)
        for side in (left, right):
            for a, b in zip(side, side[1:]):
                self._add_wall(a, b, seed + len(self.walls) * 101)
        # End caps, a little beyond the first and last waypoint.
        start = self.waypoints[0] - self.directions[0] * 1.0
        end = self.waypoints[-1] + self.directions[-1] * 1.0
        normal0 = np.array([-self.directions[0][1], self.directions[0][0]])
        normal1 = np.array([-self.directions[-1][1], self.directions[-1][0]])
        self._add_wall(start - normal0 * width / 2, start + normal0 * width / 2, seed + 7001)
        self._add_wall(end + normal1 * width / 2, end - normal1 * width / 2, seed + 7003)

    def _offset(self, distance: float) -> list[np.ndarray]:
        """The polyline offset sideways by ``distance`` (left positive), mitred at corners
        and extended 1 m beyond both ends."""
        normals = np.stack([-self.directions[:, 1], self.directions[:, 0]], axis=1)
        points = [self.waypoints[0] - self.directions[0] * 1.0 + normals[0] * distance]
        for i in range(1, len(self.waypoints) - 1):
            n = normals[i - 1] + normals[i]
            n /= np.linalg.norm(n)
            points.append(self.waypoints[i] + n * distance / float(np.dot(n, normals[i])))
        points.append(self.waypoints[-1] + self.directions[-1] * 1.0 + normals[-1] * distance)
        return points

    def _add_wall(self, a: np.ndarray, b: np.ndarray, seed: int) -> None:
        length = float(np.linalg.norm(b - a))
        tiles = max(1, math.ceil(length / TILE_M))
        tile_px = (int(TILE_M * PIXELS_PER_M), int(WALL_HEIGHT_M * PIXELS_PER_M))
        texture = np.concatenate([place_texture(seed + t, tile_px) for t in range(tiles)], axis=1)
        self.walls.append((np.asarray(a, np.float64), np.asarray(b, np.float64), length, texture))

    def point_at(self, s: float) -> tuple[np.ndarray, int]:
        """(position (2,), segment index) at arc length ``s`` along the centre line."""
        s = float(np.clip(s, 0.0, self.cumulative[-1]))
        i = int(np.clip(np.searchsorted(self.cumulative, s, side="right") - 1, 0, len(self.lengths) - 1))
        return self.waypoints[i] + self.directions[i] * (s - self.cumulative[i]), i

    def heading_at(self, s: float, ease_m: float) -> float:
        """Heading (degrees, CCW from east) at ``s``: the corridor's direction, eased
        linearly through each corner over ``ease_m`` metres a right angle, centred on it."""
        headings = np.degrees(np.arctan2(self.directions[:, 1], self.directions[:, 0]))
        unwrapped = np.degrees(np.unwrap(np.radians(headings)))
        heading = unwrapped[0]
        for i in range(1, len(unwrapped)):
            corner = self.cumulative[i]
            # A sharper corner takes longer: about 90 degrees over ``ease_m``.
            ease = ease_m * max(0.5, abs(unwrapped[i] - unwrapped[i - 1]) / 90.0)
            share = np.clip((s - (corner - ease / 2)) / ease, 0.0, 1.0)
            heading += share * (unwrapped[i] - unwrapped[i - 1])
        return float(heading)

    def corner_windows(self, ease_m: float) -> list[tuple[float, float]]:
        """The arc-length spans (start, end) over which the heading eases at each corner."""
        headings = np.degrees(np.unwrap(np.arctan2(self.directions[:, 1], self.directions[:, 0])))
        windows = []
        for i in range(1, len(headings)):
            ease = ease_m * max(0.5, abs(headings[i] - headings[i - 1]) / 90.0)
            windows.append((self.cumulative[i] - ease / 2, self.cumulative[i] + ease / 2))
        return windows

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def turns(self) -> list[float]:
        """The heading change at each inner waypoint (degrees, left positive)."""
        headings = np.degrees(np.arctan2(self.directions[:, 1], self.directions[:, 0]))
        return [((b - a + 180) % 360) - 180 for a, b in zip(headings, headings[1:])]


@dataclass
class Walk:
    """A timeline through ``corridor``: walking at ``speed`` m/s (varying by
    ``speed_jitter`` from stretch to stretch), stopping at ``stops``."""

    corridor: Corridor
    speed: float = 1.2
    turn_m: float = 1.6
    stops: tuple[Stop, ...] = ()
    shake_degrees: float = 0.6
    bounce_m: float = 0.02
    exposure: float = 0.15
    speed_jitter: float = 0.0
    seed: int = 0
    _times: np.ndarray = field(init=False, repr=False)
    _arc: np.ndarray = field(init=False, repr=False)
    _look: np.ndarray = field(init=False, repr=False)
    _grid: np.ndarray = field(init=False, repr=False)
    _xy: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        dt = 0.01
        times, arc, look = [0.0], [0.0], [0.0]
        stops = sorted(self.stops, key=lambda stop: stop.at_m)
        s, t, pace = 0.0, 0.0, self.speed
        next_change = 3.0
        while s < self.corridor.length:
            if stops and s >= stops[0].at_m:
                stop = stops.pop(0)
                steps = int(stop.duration_s / dt)
                for k in range(1, steps + 1):
                    phase = k / steps
                    # Left, right, ahead: a sine over one period.
                    times.append(t + k * dt)
                    arc.append(s)
                    look.append(stop.look_degrees * math.sin(2 * math.pi * phase))
                t += steps * dt
                continue
            if self.speed_jitter and t >= next_change:
                pace = self.speed * (1.0 + rng.uniform(-self.speed_jitter, self.speed_jitter))
                next_change = t + 3.0
            s = min(self.corridor.length, s + pace * dt)
            t += dt
            times.append(t)
            arc.append(s)
            look.append(0.0)
        self._times, self._arc, self._look = np.array(times), np.array(arc), np.array(look)
        # The walker faces the way they walk: the path integrates the eased heading, so
        # it rounds each corner (by well under the corridor's half width) instead of
        # walking the polyline's sharp bend while already turning.
        self._grid = np.arange(0.0, self.corridor.length + 0.01, 0.01)
        self._xy = np.array([self.corridor.point_at(g)[0] for g in self._grid])
        for a, b in self.corridor.corner_windows(self.turn_m):
            inside = np.flatnonzero((self._grid >= a) & (self._grid <= b))
            if len(inside) < 2:
                continue
            grid = self._grid[inside]
            angles = np.radians([self.corridor.heading_at(g, self.turn_m) for g in grid])
            steps = np.stack([np.cos(angles[:-1]), np.sin(angles[:-1])], axis=1) * np.diff(grid)[:, None]
            walked = self._xy[inside[0]] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
            # Back on the centre line where the corner ends: the gap closes along the way.
            gap = walked[-1] - self._xy[inside[-1]]
            self._xy[inside] = walked - gap * ((grid - grid[0]) / (grid[-1] - grid[0]))[:, None]

    @property
    def duration_s(self) -> float:
        return float(self._times[-1])

    def arc_at(self, t: float) -> float:
        return float(np.interp(t, self._times, self._arc))

    def time_at(self, s: float) -> float:
        """The first time the walker is ``s`` metres along (their middle time at a stop)."""
        index = int(np.searchsorted(self._arc, s - 1e-9))
        index = min(index, len(self._times) - 1)
        last = int(np.searchsorted(self._arc, s + 1e-9, side="right")) - 1
        return float((self._times[index] + self._times[max(index, last)]) / 2)

    def heading_at(self, t: float) -> float:
        """Where the body faces (degrees), without the looking around."""
        return self.corridor.heading_at(self.arc_at(t), self.turn_m)

    def pose_at(self, t: float) -> tuple[np.ndarray, float, float, float, float]:
        """(position (2,), yaw, pitch, roll degrees, height m) of the camera at ``t``."""
        s = self.arc_at(t)
        position = np.array([np.interp(s, self._grid, self._xy[:, 0]), np.interp(s, self._grid, self._xy[:, 1])])
        yaw = self.corridor.heading_at(s, self.turn_m) + float(np.interp(t, self._times, self._look))
        rng = np.random.default_rng((self.seed, int(round(t * 1000))))
        shake = rng.normal(0.0, self.shake_degrees, 3)
        height = EYE_HEIGHT_M + self.bounce_m * math.sin(2 * math.pi * 1.8 * t) * (1.0 if self._walking(t) else 0.0)
        return position, yaw + shake[0], -5.0 + shake[1], shake[2], height

    def _walking(self, t: float) -> bool:
        return self.arc_at(t + 0.05) > self.arc_at(t - 0.05)

    def segments(self, places: list[Place], half_width_s: float = 1.0) -> list[tuple[float, float, str]]:
        """The true visits: ``[start_s, end_s)`` around the time at each place."""
        out = []
        for place in places:
            t = self.time_at(place.at_m)
            out.append((max(0.0, t - half_width_s), min(self.duration_s, t + half_width_s), place.tag))
        return out


def _camera_rays(width: int, height: int, focal: float) -> np.ndarray:
    """(H, W, 3) rays in camera coordinates (x right, y down, z forward), z = 1."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([(u - width / 2) / focal, (v - height / 2) / focal, np.ones_like(u)], axis=-1)


def _world_from_camera(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3): camera axes in the world (x east, y north, z up)."""
    h = math.radians(yaw)
    forward = np.array([math.cos(h), math.sin(h), 0.0])
    right = np.array([math.sin(h), -math.cos(h), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    base = np.stack([right, down, forward], axis=1)  # columns: camera x, y, z in the world
    p, r = math.radians(pitch), math.radians(roll)
    pitch_m = np.array([[1, 0, 0], [0, math.cos(p), math.sin(p)], [0, -math.sin(p), math.cos(p)]])
    roll_m = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return base @ pitch_m @ roll_m


def render_frame(
    corridor: Corridor,
    position: np.ndarray,
    yaw: float,
    pitch: float,
    roll: float,
    height_m: float,
    size: tuple[int, int] = (480, 360),
    fov_degrees: float = 65.0,
    gain: float = 1.0,
) -> np.ndarray:
    """(H, W) uint8 gray view of the corridor from the camera's pose."""
    width, height = size
    focal = (max(width, height) / 2) / math.tan(math.radians(fov_degrees) / 2)
    rays = _camera_rays(width, height, focal) @ _world_from_camera(yaw, pitch, roll).T
    centre = np.array([position[0], position[1], height_m])
    depth = np.full((height, width), np.inf)
    image = np.zeros((height, width), np.float32)
    # Floor and ceiling: plain, a little shaded by distance.
    with np.errstate(divide="ignore", invalid="ignore"):
        floor_t = np.where(rays[..., 2] < 0, -height_m / rays[..., 2], np.inf)
        ceil_t = np.where(rays[..., 2] > 0, (WALL_HEIGHT_M - height_m) / rays[..., 2], np.inf)
    image[:] = np.where(np.isfinite(floor_t), 95.0, 175.0)
    for a, b, length, texture in corridor.walls:
        along = (b - a) / length
        normal = np.array([-along[1], along[0], 0.0])
        denominator = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (np.array([a[0], a[1], 0.0]) - centre) @ normal / denominator
        hit = centre + rays * t[..., None]
        u = (hit[..., 0] - a[0]) * along[0] + (hit[..., 1] - a[1]) * along[1]
        w = hit[..., 2]
        visible = np.isfinite(t) & (t > 0.05) & (u >= 0) & (u <= length) & (w >= 0) & (w <= WALL_HEIGHT_M)
        visible &= t < depth
        if not visible.any():
            continue
        map_x = (u * PIXELS_PER_M).astype(np.float32)
        map_y = ((WALL_HEIGHT_M - w) * PIXELS_PER_M).astype(np.float32)
        sampled = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        image[visible] = sampled[visible]
        depth[visible] = t[visible]
    floor_or_ceiling = ~np.isfinite(depth)
    shade = np.minimum(np.where(np.isfinite(floor_t), floor_t, ceil_t), 30.0)
    image[floor_or_ceiling] = (image - 1.5 * shade)[floor_or_ceiling]
    return np.clip(image * gain, 0, 255).astype(np.uint8)


def render_walk(
    walk: Walk, fps: float, size: tuple[int, int] = (480, 360), fov_degrees: float = 65.0
) -> tuple[list[float], list[np.ndarray]]:
    """The walk filmed at ``fps``: (times in seconds, (H, W) uint8 gray frames)."""
    rng = np.random.default_rng(walk.seed + 17)
    times = list(np.arange(0.0, walk.duration_s + 1e-9, 1.0 / fps))
    frames = []
    drift = 0.0
    for t in times:
        position, yaw, pitch, roll, height = walk.pose_at(t)
        drift = 0.9 * drift + rng.normal(0.0, walk.exposure / 3)
        gain = float(np.clip(1.0 + walk.exposure * math.sin(0.7 * t) + drift, 0.5, 1.6))
        frame = render_frame(walk.corridor, position, yaw, pitch, roll, height, size, fov_degrees, gain)
        noise = rng.normal(0.0, 2.0, frame.shape)
        frames.append(np.clip(frame.astype(np.float32) + noise, 0, 255).astype(np.uint8))
    return [float(t) for t in times], frames
