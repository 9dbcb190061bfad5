"""The synthetic driving world: determinism, content, geometry consistent with the ego motion."""

import torch

from stgs.classes import EMPTY
from stgs.data import SyntheticWorld
from stgs.metrics import TemporalConsistency
from stgs_kernels import GridSpec, project_points

SMALL = GridSpec.from_pc_range([-16, -16, -5, 16, 16, 3], 0.5)


def world(**kw):
    return SyntheticWorld(grid=SMALL, extent=128.0, block=32.0, image_size=(32, 48), **kw)


def test_deterministic_and_seeded():
    a, b, c = world(seed=3), world(seed=3), world(seed=4)
    fa, fb, fc = a.frame(2), b.frame(2), c.frame(2)
    for k in ("images", "labels", "lidar2img", "lidar2global"):
        assert torch.equal(fa[k], fb[k])
    assert not torch.equal(fa["labels"], fc["labels"])


def test_content_and_format():
    w = world(seed=0, num_users=200)
    clip = w.clip(5, num_frames=3)
    assert clip["images"].shape == (3, 6, 3, 32, 48) and clip["lidar2img"].shape == (3, 6, 4, 4)
    assert clip["lidar2global"].shape == (3, 4, 4) and clip["labels"].shape == SMALL.shape
    assert 0 <= clip["images"].min() and clip["images"].max() <= 1
    present = set(torch.unique(clip["labels"]).tolist())
    assert {11, 13, EMPTY} <= present  # road, sidewalk and free space around the ego
    assert present & {2, 3, 4, 6, 7, 10}, "no road user in view"
    # the ego drives along x at ego_speed
    step = clip["lidar2global"][1, :3, 3] - clip["lidar2global"][0, :3, 3]
    torch.testing.assert_close(step, torch.tensor([w.ego_speed * w.frame_dt, 0.0, 0.0]))


def test_static_world_is_temporally_consistent_and_users_move():
    still = world(seed=1, num_users=0)
    tc = TemporalConsistency(SMALL)
    for i in range(4):  # 4 m per frame: whole voxels, so the alignment is exact
        f = still.frame(i)
        tc.update(f["labels"], f["lidar2global"], "s")
    assert tc.compute()["mstcv"] == 0.0
    busy = world(seed=1, num_users=300)
    tc = TemporalConsistency(SMALL)
    for i in range(3):
        f = busy.frame(i)
        tc.update(f["labels"], f["lidar2global"], "s")
    assert tc.compute()["mstcv"] > 0.0


def test_cameras_see_the_labelled_geometry():
    # a rendered pixel's class is the class of the voxel just behind its hit point
    w = world(seed=2, num_users=100)
    f = w.frame(0)
    from stgs_kernels.render import render_voxels

    H, W = w.image_size
    out = render_voxels(f["labels"][None], SMALL, f["lidar2img"][None], w.image_size)
    label, depth = out["label"][0], out["depth"][0]  # [N, H, W]
    hit = label >= 0
    assert hit.float().mean() > 0.3
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    agree = []
    for n in range(label.shape[0]):
        d = depth[n].double() + 0.02
        pix = torch.stack([u * d, v * d, d, torch.ones_like(d)], -1).reshape(-1, 4)
        x = (pix @ torch.linalg.inv(f["lidar2img"][n].double()).T)[:, :3]
        idx = torch.floor((x - torch.tensor(SMALL.origin, dtype=torch.float64)) / SMALL.voxel_size).long()
        idx = idx.clamp(torch.zeros(3, dtype=torch.long), torch.tensor(SMALL.shape) - 1)
        behind = f["labels"][idx[:, 0], idx[:, 1], idx[:, 2]].reshape(H, W)
        agree.append((behind == label[n])[hit[n]])
    assert torch.cat(agree).float().mean() > 0.99
    # and voxel centres project into the cameras
    occ = (f["labels"] != EMPTY).nonzero()[:200].float()
    centres = torch.tensor(SMALL.origin) + (occ + 0.5) * SMALL.voxel_size
    _, visible = project_points(centres[None, :, None], f["lidar2img"][None], w.image_size)
    assert visible.any()
