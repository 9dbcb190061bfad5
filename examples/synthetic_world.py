"""Generate a few frames of the synthetic driving world and save pictures of what the cameras see.

Writes synthetic_cameras.png (the six surround images of the last frame) and synthetic_bev.png
(bird's-eye views of the labels of three consecutive frames). CPU is enough (a few seconds).

    python examples/synthetic_world.py [--device cpu|cuda] [--out-dir .]
"""

import argparse
import os

import torch

from stgs.data import SyntheticWorld
from stgs.viz import birds_eye, camera_figure, classes_in, figure, save, upscale
from stgs_kernels import quiet_warp


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="all of Warp's messages")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="where the ray caster runs")
    p.add_argument("--out-dir", default=".")
    args = p.parse_args(argv)
    quiet_warp(verbose=args.debug)  # Warp's banner and load lines only with --debug
    cams_png = os.path.join(args.out_dir, "synthetic_cameras.png")
    bev_png = os.path.join(args.out_dir, "synthetic_bev.png")
    world = SyntheticWorld(seed=0)
    clip = world.clip(index=4, num_frames=3, device=args.device)
    save(cams_png, camera_figure(clip["images"][-1], world.camera_names(), title=f"{clip['scene']}, frame 4"))
    labels = [world.labels(world.ego_pose(t * world.frame_dt), t * world.frame_dt) for t in (2, 3, 4)]
    panels = [(f"frame {t}", upscale(birds_eye(lab), 3)) for t, lab in zip((2, 3, 4), labels)]
    save(bev_png, figure([panels], title="bird's-eye view of the labels (x ahead to the right, y left up)",
                         key=classes_in(*labels)))
    counts = torch.bincount(clip["labels"].flatten(), minlength=18)
    print(f"scene {clip['scene']}: images {tuple(clip['images'].shape)}, labels {tuple(clip['labels'].shape)}, "
          f"{int((counts[:17]).sum())} occupied voxels; wrote {cams_png} and {bev_png}")


if __name__ == "__main__":
    main()
