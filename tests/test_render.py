"""The voxel ray caster against the exact all-boxes reference."""

import torch

from stgs_kernels import GridSpec
from stgs_kernels.render import reference as ref
from stgs_kernels.render import render_voxels
from stgs_kernels.testing import surround_lidar2img

GRID = GridSpec(origin=(-6.0, -6.0, -1.0), voxel_size=0.5, shape=(24, 24, 8))


def scene(seed=0, density=0.03):
    gen = torch.Generator().manual_seed(seed)
    labels = torch.full(GRID.shape, 17, dtype=torch.long)
    occ = torch.rand(GRID.shape, generator=gen) < density
    labels[occ] = torch.randint(1, 17, (int(occ.sum()),), generator=gen)
    labels[:, :, 0] = 11  # a floor
    labels[10:14, 10:14, :] = 17  # keep the cameras' surroundings free
    return labels


def test_matches_reference(device):
    labels = scene()
    cams = surround_lidar2img(1, 4, (24, 32), height=1.2).float()
    out = render_voxels(labels[None].to(device), GRID, cams.to(device), (24, 32))
    depth, label, face = ref.raycast(labels, GRID, cams[0], (24, 32))
    got_label = out["label"][0].cpu()
    assert (got_label >= 0).float().mean() > 0.3  # the scene is seen (the upper half is mostly sky)
    agree = got_label == label
    assert agree.float().mean() > 0.998, f"{(~agree).sum()} of {agree.numel()} rays disagree"
    torch.testing.assert_close(out["depth"][0].cpu()[agree].double(), depth[agree], rtol=1e-4, atol=1e-4)
    hit = agree & (label >= 0)
    assert (out["face"][0].cpu()[hit] == face[hit]).float().mean() > 0.998
    img = out["image"]
    assert img.shape == (1, 4, 3, 24, 32) and img.min() >= 0 and img.max() <= 1


def test_empty_scene_and_camera_outside_grid(device):
    empty = torch.full(GRID.shape, 17, dtype=torch.long)
    cams = surround_lidar2img(2, 2, (8, 8)).float()
    out = render_voxels(empty[None].expand(2, -1, -1, -1).to(device), GRID, cams.to(device), (8, 8))
    assert (out["label"] == -1).all() and (out["depth"] == 0).all()
    # a camera 20 m outside the grid looking at it still sees the floor and objects
    labels = scene(1)
    far = surround_lidar2img(1, 1, (16, 16), height=1.0).float()
    far[0, 0] = far[0, 0] @ torch.tensor([[1, 0, 0, 20.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    out = render_voxels(labels[None].to(device), GRID, far.to(device), (16, 16))
    depth, label, _ = ref.raycast(labels, GRID, far[0], (16, 16))
    assert (out["label"][0].cpu() == label).float().mean() > 0.99
