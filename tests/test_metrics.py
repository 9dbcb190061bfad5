"""IoU / mIoU and STCV against hand-built cases."""

import math

import pytest
import torch

from stgs.classes import EMPTY
from stgs.metrics import OccupancyMetrics, TemporalConsistency
from stgs_kernels import GridSpec


def test_iou_miou_by_hand():
    label = torch.full((1, 4, 1, 1), EMPTY)
    label[0, :, 0, 0] = torch.tensor([4, 4, 0, EMPTY])  # car, car, ignored, empty
    pred = torch.tensor([4, 11, 4, 4]).reshape(1, 4, 1, 1)  # car, road, (ignored), car on empty
    m = OccupancyMetrics()
    m.update(pred, label)
    r = m.compute()
    # geometry over the 3 counted voxels: TP 2 (both cars occupied), FP 1 (empty predicted car), FN 0
    assert r["iou"] == pytest.approx(2 / 3)
    # car: TP 1, FP 1 (on empty), FN 1 (predicted road) -> 1/3; road: TP 0, FP 1 -> 0
    assert r["per_class"]["car"] == pytest.approx(1 / 3)
    assert r["per_class"]["driveable_surface"] == 0.0
    assert math.isnan(r["per_class"]["bus"])
    assert r["miou"] == pytest.approx((1 / 3 + 0.0) / 2)


def test_accumulates_over_the_split_not_per_frame():
    a, b = OccupancyMetrics(), OccupancyMetrics()
    gen = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 18, (4, 6, 6, 3), generator=gen)
    preds = torch.randint(0, 18, (4, 6, 6, 3), generator=gen)
    a.update(preds, labels)
    for i in range(4):
        b.update(preds[i:i + 1], labels[i:i + 1])
    assert a.compute() == b.compute()
    logits = torch.nn.functional.one_hot(preds, 18).permute(0, 4, 1, 2, 3).float()
    c = OccupancyMetrics()
    c.update(logits, labels)
    assert c.compute() == a.compute()


def world_labels(grid: GridSpec, pose: torch.Tensor, seed=0) -> torch.Tensor:
    """Labels of a static world (a function of global position) sampled at the grid of ``pose``."""
    x = grid.centers(dtype=torch.float64).reshape(-1, 3)
    g = x @ pose[:3, :3].T + pose[:3, 3]
    cell = torch.floor(g / grid.voxel_size).long()
    h = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791) ^ seed
    lab = torch.where(h % 3 == 0, torch.full_like(h, EMPTY), 1 + h.abs() % 16)
    return lab.reshape(grid.shape)


def pose(tx, ty, yaw_quarters=0):
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][yaw_quarters % 4]
    p = torch.eye(4, dtype=torch.float64)
    p[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    p[0, 3], p[1, 3] = tx, ty
    return p


def test_static_world_from_moving_ego_has_stcv_zero():
    grid = GridSpec(origin=(-4.0, -4.0, -1.0), voxel_size=0.5, shape=(16, 16, 4))
    tc = TemporalConsistency(grid)
    # moves by whole voxels and quarter turns about a voxel corner: alignment is exact
    for p in [pose(0, 0), pose(1.0, 0.5), pose(2.0, 0.5, 1), pose(2.5, -1.0, 2)]:
        tc.update(world_labels(grid, p), p, "scene-a")
    r = tc.compute()
    assert r["mstcv"] == 0.0 and r["maxstcv"] == 0.0 and list(r["per_scene"]) == ["scene-a"]


def test_changes_counted_only_on_voxels_occupied_in_both():
    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(4, 1, 1))
    tc = TemporalConsistency(grid)
    p = pose(0, 0)
    tc.update(torch.tensor([4, 4, EMPTY, 4]).reshape(4, 1, 1), p, "s")
    tc.update(torch.tensor([4, 10, 4, EMPTY]).reshape(4, 1, 1), p, "s")  # 2 voxels in both, 1 changed
    tc.update(torch.tensor([4, 10, 4, EMPTY]).reshape(4, 1, 1), p, "s")  # 3 in both, none changed
    tc.update(torch.tensor([4, 4, 4, 4]).reshape(4, 1, 1), p, "t")  # new scene: no pair yet
    tc.update(torch.tensor([7, 7, 7, 7]).reshape(4, 1, 1), p, "t")  # all 4 changed
    r = tc.compute()
    assert r["per_scene"]["s"] == pytest.approx((1 / 2 + 0) / 2)
    assert r["per_scene"]["t"] == 1.0
    assert r["mstcv"] == pytest.approx((0.25 + 1.0) / 2)
    assert r["minstcv"] == pytest.approx(0.25) and r["maxstcv"] == 1.0


def test_ego_motion_alignment_detects_a_moved_object():
    grid = GridSpec(origin=(-4.0, -4.0, -1.0), voxel_size=0.5, shape=(16, 16, 4))
    tc = TemporalConsistency(grid)
    p0, p1 = pose(0, 0), pose(1.0, 0)
    l0 = world_labels(grid, p0)
    l1 = world_labels(grid, p1).clone()
    l1[5, 5, :] = torch.where(l1[5, 5, :] == 4, 5, 4)  # one column changes class (stays occupied)
    tc.update(l0, p0, "s")
    tc.update(l1, p1, "s")
    value = tc.compute()["mstcv"]
    occupied = ((world_labels(grid, p1) != EMPTY)[:14] ).sum()  # 2 of 16 x-slices leave the old grid
    assert 0 < value <= 4 / occupied.item() + 1e-9


def test_bad_input():
    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(4, 1, 1))
    tc = TemporalConsistency(grid)
    with pytest.raises(ValueError, match="grid"):
        tc.update(torch.zeros(3, 1, 1, dtype=torch.long), pose(0, 0), "s")
    with pytest.raises(ValueError, match="lidar2global"):
        tc.update(torch.zeros(4, 1, 1, dtype=torch.long), torch.eye(3), "s")
    with pytest.raises(TypeError, match="grid"):
        TemporalConsistency((4, 1, 1))
    with pytest.raises(ValueError, match="shape"):
        OccupancyMetrics().update(torch.zeros(1, 2, 2, 2, dtype=torch.long), torch.zeros(1, 2, 2, 3, dtype=torch.long))
