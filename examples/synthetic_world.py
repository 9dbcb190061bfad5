"""Generate a few frames of the synthetic driving world and save pictures of what the cameras see.

Writes synthetic_cameras.png (the six surround images of the last frame) and synthetic_bev.png
(bird's-eye views of the labels of three consecutive frames). CPU is enough (a few seconds).
"""

import torch

from stgs.data import SyntheticWorld
from stgs.viz import birds_eye, camera_mosaic, write_png

world = SyntheticWorld(seed=0)
clip = world.clip(index=4, num_frames=3)
write_png("synthetic_cameras.png", camera_mosaic(clip["images"][-1]))
bevs = [birds_eye(world.labels(world.ego_pose(t * world.frame_dt), t * world.frame_dt)) for t in (2, 3, 4)]
write_png("synthetic_bev.png", torch.cat(bevs, dim=1))
counts = torch.bincount(clip["labels"].flatten(), minlength=18)
print(f"scene {clip['scene']}: images {tuple(clip['images'].shape)}, labels {tuple(clip['labels'].shape)}, "
      f"{int((counts[:17]).sum())} occupied voxels; wrote synthetic_cameras.png and synthetic_bev.png")
