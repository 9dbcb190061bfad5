"""A procedural driving world: labelled voxel geometry, moving road users, an ego car and six surround cameras
rendered by the Warp ray caster. Needs no download; seeded and deterministic.

Frames follow the model's batch format (without B): ``images [T, N, 3, H, W]``, ``lidar2img
[T, N, 4, 4]``, ``lidar2global [T, 4, 4]``, ``scene`` and ``labels [X, Y, Z]`` of the last frame.

The world (global frame, metres, ground at z = 0): a grid of roads (driveable surface) with sidewalks,
terrain with patches of other flat ground, buildings (manmade) in the blocks, trees (vegetation), barriers
and traffic cones along the kerbs, and cars, trucks, buses, pedestrians, bicycles and motorcycles that move
along the roads and sidewalks. The ego drives along a road; its LiDAR frame sits 1.8 m above the ground
(as nuScenes' LIDAR_TOP), so labels are sampled on the occupancy grid in that frame, and the cameras look
outwards on a ring at the LiDAR's height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import torch

from stgs.classes import EMPTY
from stgs_kernels import GridSpec
from stgs_kernels.render import render_voxels

# class ids (stgs.classes.CLASS_NAMES)
BARRIER, BICYCLE, BUS, CAR, MOTORCYCLE, PEDESTRIAN, CONE, TRUCK = 1, 2, 3, 4, 6, 7, 8, 10
ROAD, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = 11, 12, 13, 14, 15, 16
LIDAR_HEIGHT = 1.8

# road users: class, (length, width, height) in metres, speed in m/s, on the road (True) or sidewalk
ROAD_USERS = [(CAR, (4.5, 1.9, 1.6), 7.0, True), (TRUCK, (8.0, 2.5, 3.2), 5.0, True),
              (BUS, (11.0, 2.8, 3.3), 5.0, True), (MOTORCYCLE, (2.0, 0.8, 1.5), 8.0, True),
              (BICYCLE, (1.8, 0.6, 1.6), 3.0, False), (PEDESTRIAN, (0.6, 0.6, 1.8), 1.4, False)]


@dataclass
class SyntheticWorld:
    """A seeded world and the ego's drive through it.

    Args:
        seed: everything follows from it.
        grid: the occupancy grid in the LiDAR frame (default: the nuScenes 200 x 200 x 16 of 0.5 m).
        extent: side of the square world (metres); block: road spacing; road_width; sidewalk_width.
        num_users: moving road users; ego_speed (m/s) and frame_dt (s, nuScenes key frames: 0.5).
        image_size: (H, W) of the cameras; num_cams on a ring; fov_deg horizontal field of view.
    """

    seed: int = 0
    grid: GridSpec = field(default_factory=lambda: GridSpec.from_pc_range([-50, -50, -5, 50, 50, 3], 0.5))
    extent: float = 320.0
    block: float = 64.0
    road_width: float = 10.0
    sidewalk_width: float = 3.0
    num_users: int = 60
    ego_speed: float = 8.0
    frame_dt: float = 0.5
    image_size: tuple = (112, 200)
    num_cams: int = 6
    fov_deg: float = 70.0

    def __post_init__(self):
        self.voxel = self.grid.voxel_size
        gen = torch.Generator().manual_seed(self.seed)
        n = int(round(self.extent / self.voxel))
        self.world_shape = (n, n, int(math.ceil(20.0 / self.voxel)))  # up to 20 m above the ground
        self.origin = (-self.extent / 2, -self.extent / 2, 0.0)
        self.static = self._build_static(gen)
        self.users = self._build_users(gen)
        self.ego_lane = float(self.block * round(float(torch.rand((), generator=gen)) * 2 - 1) - 2.5)
        self.ego_start = float(torch.rand((), generator=gen) * self.extent * 0.5 - self.extent * 0.25)

    # ------------------------------------------------------------------ world building

    def _axis(self, n):
        return torch.arange(n, dtype=torch.float64) * self.voxel + self.origin[0] + self.voxel / 2

    def _road_distance(self, x):
        """Distance from a coordinate to the nearest road centre line along that axis."""
        return (torch.remainder(x + self.block / 2, self.block) - self.block / 2).abs()

    def _build_static(self, gen) -> torch.Tensor:
        X, Y, Z = self.world_shape
        xs, ys = self._axis(X), self._axis(Y)
        dx = self._road_distance(xs)[:, None].expand(X, Y)
        dy = self._road_distance(ys)[None, :].expand(X, Y)
        d = torch.minimum(dx, dy)
        half = self.road_width / 2
        ground = torch.full((X, Y), TERRAIN, dtype=torch.uint8)
        patches = torch.rand(X // 16 + 1, Y // 16 + 1, generator=gen) < 0.25
        ground[patches.repeat_interleave(16, 0)[:X].repeat_interleave(16, 1)[:, :Y]] = OTHER_FLAT
        ground[d < half + self.sidewalk_width] = SIDEWALK
        ground[d < half] = ROAD
        world = torch.full((X, Y, Z), EMPTY, dtype=torch.uint8)
        world[:, :, 0] = ground
        # buildings: boxes inside the blocks, clear of the sidewalks
        margin = half + self.sidewalk_width + 2.0
        first = int(math.floor(-self.extent / 2 / self.block))
        blocks = range(first, -first)
        for bx in blocks:
            for by in blocks:
                # road centre lines run at multiples of ``block``; block centres half-way between
                cx = (bx + 0.5) * self.block
                cy = (by + 0.5) * self.block
                for _ in range(int(torch.randint(1, 4, (), generator=gen))):
                    free = self.block / 2 - margin
                    w = float(torch.rand((), generator=gen)) * free * 0.8 + 4.0
                    l_ = float(torch.rand((), generator=gen)) * free * 0.8 + 4.0
                    h = float(torch.rand((), generator=gen)) * 12.0 + 4.0
                    ox = cx + (float(torch.rand((), generator=gen)) * 2 - 1) * max(free - w / 2, 0)
                    oy = cy + (float(torch.rand((), generator=gen)) * 2 - 1) * max(free - l_ / 2, 0)
                    self._box(world, ox - w / 2, ox + w / 2, oy - l_ / 2, oy + l_ / 2, 0.0, h, MANMADE)
        # trees on terrain: trunk + crown
        flat = (ground == TERRAIN).nonzero()
        pick = flat[torch.randperm(flat.shape[0], generator=gen)[: max(1, flat.shape[0] // 900)]]
        for ix, iy in pick.tolist():
            x, y = float(xs[ix]), float(ys[iy])
            if world[ix, iy, 1] != EMPTY:
                continue
            r = float(torch.rand((), generator=gen)) * 1.5 + 1.5
            self._box(world, x - 0.25, x + 0.25, y - 0.25, y + 0.25, 0.0, 3.0, VEGETATION)
            self._box(world, x - r, x + r, y - r, y + r, 2.5, 2.5 + 2 * r, VEGETATION)
        # barriers and cones at the kerb
        kerb = ((d > half - 0.6) & (d < half) & (ground == ROAD)).nonzero()
        pick = kerb[torch.randperm(kerb.shape[0], generator=gen)[: max(1, kerb.shape[0] // 400)]]
        for k, (ix, iy) in enumerate(pick.tolist()):
            x, y = float(xs[ix]), float(ys[iy])
            if k % 2:
                self._box(world, x - 0.25, x + 0.25, y - 0.25, y + 0.25, 0.0, 0.75, CONE)
            else:
                self._box(world, x - 1.0, x + 1.0, y - 0.25, y + 0.25, 0.0, 1.0, BARRIER)
        return world

    def _box(self, world, x0, x1, y0, y1, z0, z1, cls):
        v, o = self.voxel, self.origin
        i0, i1 = int(math.floor((x0 - o[0]) / v)), int(math.ceil((x1 - o[0]) / v))
        j0, j1 = int(math.floor((y0 - o[1]) / v)), int(math.ceil((y1 - o[1]) / v))
        k0, k1 = int(math.floor((z0 - o[2]) / v)) + 1, int(math.ceil((z1 - o[2]) / v)) + 1  # layer 0 is ground
        X, Y, Z = world.shape
        world[max(i0, 0):max(min(i1, X), 0), max(j0, 0):max(min(j1, Y), 0), max(k0, 1):max(min(k1, Z), 1)] = cls

    def _build_users(self, gen) -> list:
        users = []
        half = self.road_width / 2
        for _ in range(self.num_users):
            cls, size, speed, on_road = ROAD_USERS[int(torch.randint(0, len(ROAD_USERS), (), generator=gen))]
            along_x = bool(torch.rand((), generator=gen) < 0.5)
            half = int(self.extent / self.block / 2)
            line = self.block * float(torch.randint(-half, half + 1, (), generator=gen))
            direction = 1.0 if torch.rand((), generator=gen) < 0.5 else -1.0
            offset = (half / 2 if on_road else half + self.sidewalk_width / 2) * (-direction if along_x else direction)
            start = float(torch.rand((), generator=gen)) * self.extent - self.extent / 2
            users.append(dict(cls=cls, size=size, speed=speed * direction, along_x=along_x, line=line + offset,
                              start=start))
        return users

    # ------------------------------------------------------------------ frames

    def user_boxes(self, time: float) -> list:
        """(class, centre x, y, z, length, width, height, yaw) of every road user at ``time`` (global frame)."""
        boxes = []
        for u in self.users:
            s = (u["start"] + u["speed"] * time + self.extent / 2) % self.extent - self.extent / 2
            yaw = 0.0 if u["along_x"] else math.pi / 2
            if u["speed"] < 0:
                yaw += math.pi
            x, y = (s, u["line"]) if u["along_x"] else (u["line"], s)
            L, W, H = u["size"]
            boxes.append((u["cls"], x, y, H / 2, L, W, H, yaw))
        return boxes

    def ego_pose(self, time: float) -> torch.Tensor:
        """``lidar2global [4, 4]`` of the ego's LiDAR at ``time``: driving along +x in the right lane."""
        x = (self.ego_start + self.ego_speed * time + self.extent / 2) % self.extent - self.extent / 2
        pose = torch.eye(4, dtype=torch.float64)
        pose[:3, 3] = torch.tensor([x, self.ego_lane, LIDAR_HEIGHT], dtype=torch.float64)
        return pose

    def labels(self, pose: torch.Tensor, time: float) -> torch.Tensor:
        """``[X, Y, Z]`` int64 labels on the occupancy grid of the LiDAR frame at ``pose`` and ``time``."""
        pts = self.grid.centers(dtype=torch.float64).reshape(-1, 3)
        g = pts @ pose[:3, :3].T + pose[:3, 3]
        o = torch.tensor(self.origin, dtype=torch.float64)
        idx = torch.floor((g - o) / self.voxel).long()
        shape = torch.tensor(self.world_shape)
        idx[:, :2] = torch.remainder(idx[:, :2], shape[:2])  # the world wraps around
        # ground layer 0 holds z in [0, voxel) above the ground: shift so that z < 0 is below ground (empty)
        k = idx[:, 2] + 1
        inside = (k >= 0) & (k < shape[2])
        lab = torch.full((pts.shape[0],), EMPTY, dtype=torch.long)
        lab[inside] = self.static[idx[inside, 0], idx[inside, 1], k[inside]].long()
        for cls, x, y, z, L, W, H, yaw in self.user_boxes(time):
            dxy = g[:, :2] - torch.tensor([x, y], dtype=torch.float64)
            c, s = math.cos(yaw), math.sin(yaw)
            lx = dxy[:, 0] * c + dxy[:, 1] * s
            ly = -dxy[:, 0] * s + dxy[:, 1] * c
            box = (lx.abs() <= L / 2) & (ly.abs() <= W / 2) & (g[:, 2] >= 0) & (g[:, 2] <= H)
            lab[box] = cls
        return lab.reshape(self.grid.shape)

    def cameras(self) -> torch.Tensor:
        """``lidar2img [N, 4, 4]`` of the surround ring (fixed on the ego)."""
        H, W = self.image_size
        f = 0.5 * W / math.tan(math.radians(self.fov_deg) / 2)
        K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
        mats = []
        for n in range(self.num_cams):
            yaw = 2 * math.pi * n / self.num_cams
            fwd = [math.cos(yaw), math.sin(yaw), 0.0]
            right = [math.sin(yaw), -math.cos(yaw), 0.0]
            E = torch.eye(4, dtype=torch.float64)
            E[:3, :3] = torch.tensor([right, [0.0, 0.0, -1.0], fwd], dtype=torch.float64)
            mats.append(K @ E)
        return torch.stack(mats)

    def camera_names(self) -> list:
        """The ring's camera names by heading (``front``, ``front-left`` (60 degrees to the left), ...,
        ``front-right``); headings between the eight compass names are given in degrees."""
        named = {0: "front", 45: "front-left", 60: "front-left", 90: "left", 120: "back-left", 135: "back-left",
                 180: "back", 225: "back-right", 240: "back-right", 270: "right", 300: "front-right",
                 315: "front-right"}
        headings = (360 * n / self.num_cams for n in range(self.num_cams))
        return [named.get(deg, f"{deg:g} deg left") for deg in headings]

    def frame(self, index: int, device: Optional[torch.device] = None) -> dict:
        """One frame: images ``[N, 3, H, W]``, lidar2img, lidar2global ``[4, 4]``, labels ``[X, Y, Z]``."""
        time = index * self.frame_dt
        pose = self.ego_pose(time)
        labels = self.labels(pose, time)
        cams = self.cameras()
        out = render_voxels(labels[None].to(device or "cpu"), self.grid, cams[None].float().to(device or "cpu"),
                            self.image_size)
        return {"images": out["image"][0].cpu(), "lidar2img": cams.float(), "lidar2global": pose.float(),
                "labels": labels, "time": time}

    def clip(self, index: int, num_frames: int = 1, scene: Optional[str] = None,
             device: Optional[torch.device] = None) -> dict:
        """``num_frames`` consecutive frames ending at ``index``, in the batch format (without B), rendered on
        ``device`` (default CPU) and returned on the CPU."""
        frames = [self.frame(i, device) for i in range(index - num_frames + 1, index + 1)]
        return {"images": torch.stack([f["images"] for f in frames]),
                "lidar2img": torch.stack([f["lidar2img"] for f in frames]),
                "lidar2global": torch.stack([f["lidar2global"] for f in frames]),
                "scene": scene or f"synthetic-{self.seed}", "labels": frames[-1]["labels"]}


class SyntheticDataset(torch.utils.data.Dataset):
    """Map-style dataset of synthetic clips in the batch format (without B), for a config.

    Scenes are worlds with seeds ``seed_base + i`` (train: 0.., val: 10,000..); each scene is a drive of
    ``frames_per_scene`` frames, and item (scene, f) is the clip of ``config.num_frames`` frames ending at
    frame f >= num_frames - 1. Frames are rendered once, on first use, and kept (``cache=True``).
    """

    def __init__(self, config, split: str = "train", num_scenes: int = 2, frames_per_scene: int = 8,
                 cache: bool = True, world_kwargs: Optional[dict] = None):
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        self.config = config
        grid = GridSpec.from_pc_range(list(config.pc_range), config.voxel_size)
        base = 0 if split == "train" else 10_000
        kw = dict(world_kwargs or {})
        self.worlds = [SyntheticWorld(seed=base + i, grid=grid, image_size=tuple(config.image_size),
                                      num_cams=config.num_cams, **kw) for i in range(num_scenes)]
        self.frames_per_scene = frames_per_scene
        T = config.num_frames
        if frames_per_scene < T:
            raise ValueError(f"frames_per_scene ({frames_per_scene}) must be >= num_frames ({T})")
        self.index = [(s, f) for s in range(num_scenes) for f in range(T - 1, frames_per_scene)]
        self.cache = {} if cache else None

    def __len__(self) -> int:
        return len(self.index)

    def _frame(self, s: int, f: int) -> dict:
        if self.cache is None:
            return self.worlds[s].frame(f)
        if (s, f) not in self.cache:
            self.cache[(s, f)] = self.worlds[s].frame(f)
        return self.cache[(s, f)]

    def __getitem__(self, i: int) -> dict:
        s, f = self.index[i]
        T = self.config.num_frames
        frames = [self._frame(s, t) for t in range(f - T + 1, f + 1)]
        return {"images": torch.stack([x["images"] for x in frames]),
                "lidar2img": torch.stack([x["lidar2img"] for x in frames]),
                "lidar2global": torch.stack([x["lidar2global"] for x in frames]),
                "scene": f"synthetic-{self.worlds[s].seed}", "frame": f, "labels": frames[-1]["labels"]}


def collate(items: list) -> dict:
    """Stack dataset items into a batch (strings and ints become lists)."""
    out = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    return out
