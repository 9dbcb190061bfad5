"""The nuScenes + SurroundOcc reader on a tiny fixture written here in exactly that on-disk format."""

import math
import os
import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from stgs.config import STGSConfig
from stgs.data.nuscenes import CAMERAS, NuScenesOccupancy, quaternion_matrix

W0, H0 = 160, 90  # original image size of the fixture


def matrix_quaternion(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return [w, x, y, z]


def yaw(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


CAM_AXES = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)  # camera (x right, y down, z fwd) -> ego
CAM_YAWS = [0, -55, 55, 180, 110, -110]  # degrees, in CAMERAS order
K = np.array([[80.0, 0, W0 / 2], [0, 80.0, H0 / 2], [0, 0, 1]])
MARK = np.array([2.0, 0.5, 0.3])  # a point in the LiDAR frame, in front of CAM_FRONT


def write_fixture(root, frames=3, corrupt=None):
    os.makedirs(os.path.join(root, "samples"), exist_ok=True)
    infos = []
    for f in range(frames):
        lidar_calib = {"rotation": matrix_quaternion(yaw(0.02)), "translation": [0.9, 0.0, 1.8]}
        ego_pose = {"rotation": matrix_quaternion(yaw(0.1 * f)), "translation": [10.0 + 4 * f, 5.0, 0.0]}
        data = {"LIDAR_TOP": {"filename": f"samples/lidar_{f}.bin", "calib": lidar_calib, "pose": ego_pose}}
        lidar2ego = np.eye(4)
        lidar2ego[:3, :3] = quaternion_matrix(lidar_calib["rotation"])
        lidar2ego[:3, 3] = lidar_calib["translation"]
        for cam, a in zip(CAMERAS, CAM_YAWS):
            R = yaw(math.radians(a)) @ CAM_AXES
            calib = {"rotation": matrix_quaternion(R), "translation": [1.0, 0.0, 1.5], "camera_intrinsic": K.tolist()}
            path = f"samples/{cam}_{f}.jpg"
            data[cam] = {"filename": path, "calib": calib, "pose": ego_pose}
            img = np.full((H0, W0, 3), 90, dtype=np.uint8)
            if cam == "CAM_FRONT":
                cam2ego = np.eye(4)
                cam2ego[:3, :3], cam2ego[:3, 3] = R, calib["translation"]
                p = np.linalg.inv(cam2ego) @ lidar2ego @ np.append(MARK, 1.0)
                u, v = (K @ p[:3])[:2] / p[2]
                img[int(v) - 4:int(v) + 5, int(u) - 4:int(u) + 5] = [255, 0, 0]
            Image.fromarray(img).save(os.path.join(root, path), quality=95)
        occ = f"samples/occ_{f}.npy"
        labels = np.array([[1, 2, 3, 4], [10, 11, 2, 11], [31, 31, 7, 16], [0, 0, 0, 0]], dtype=np.int64)
        np.save(os.path.join(root, occ), labels)
        infos.append({"token": f"tok{f}", "timestamp": 1_000_000 * f, "occ_path": occ, "data": data})
    with open(os.path.join(root, "infos.pkl"), "wb") as fh:
        pickle.dump({"infos": {"scene-1": infos}, "metadata": [("scene-1", i) for i in range(frames)]}, fh)
    if corrupt == "image":
        open(os.path.join(root, "samples/CAM_BACK_1.jpg"), "wb").write(b"garbage")
    if corrupt == "labels":
        os.remove(os.path.join(root, "samples/occ_2.npy"))
    return os.path.join(root, "infos.pkl")


def config():
    cfg = STGSConfig.preset("tiny")
    cfg.image_size = (48, 80)
    return cfg


def red_at(item, t, u, v):
    img = item["images"][t, 0]  # CAM_FRONT
    return img[0, int(v), int(u)] > 0.6 and img[1, int(v), int(u)] < 0.4


@pytest.mark.parametrize("train,seed", [(False, 0), (True, 0), (True, 1), (True, 2)])  # flips happen in these
def test_projection_survives_augmentation(tmp_path, train, seed):
    info = write_fixture(str(tmp_path))
    ds = NuScenesOccupancy(config(), info, str(tmp_path), train=train, seed=seed)
    assert len(ds) == 3
    for i in range(len(ds)):
        item = ds[i]
        assert item["images"].shape == (2, 6, 3, 48, 80) and item["labels"].shape == (32, 32, 8)
        p = item["lidar2img"][-1, 0].double() @ torch.tensor([*MARK, 1.0], dtype=torch.float64)
        u, v = (p[:2] / p[2]).tolist()
        assert 0 <= u < 80 and 0 <= v < 48
        assert red_at(item, -1, u, v), f"the marked point projects to ({u:.1f}, {v:.1f}) off the mark"


def test_labels_poses_and_clips(tmp_path):
    info = write_fixture(str(tmp_path))
    ds = NuScenesOccupancy(config(), info, str(tmp_path))
    item = ds[2]
    lab = item["labels"]
    assert lab[1, 2, 3] == 4 and lab[10, 11, 2] == 11 and lab[31, 31, 7] == 16 and lab[0, 0, 0] == 0
    assert (lab == 17).sum() == lab.numel() - 4
    # the clip holds frames 1 and 2; the ego moved 4 m along x in global
    moved = item["lidar2global"][1, :3, 3] - item["lidar2global"][0, :3, 3]
    assert abs(float(moved[0]) - 4.0) < 0.5
    first = ds[0]  # at the scene start, frame 0 stands in for the missing history
    assert torch.equal(first["lidar2global"][0], first["lidar2global"][1])


@pytest.mark.parametrize("what,word", [("image", "CAM_BACK_1.jpg"), ("labels", "occ_2.npy")])
def test_corrupt_or_missing_files_are_named(tmp_path, what, word):
    info = write_fixture(str(tmp_path), corrupt=what)
    ds = NuScenesOccupancy(config(), info, str(tmp_path))
    with pytest.raises(ValueError, match=word):
        for i in range(len(ds)):
            ds[i]
    (tmp_path / "bad.pkl").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.pkl"):
        NuScenesOccupancy(config(), str(tmp_path / "bad.pkl"), str(tmp_path))


def test_train_command_reads_nuscenes(tmp_path):
    from stgs.cli import main

    info = write_fixture(str(tmp_path / "data"))
    out = str(tmp_path / "run")
    assert main(["train", "tiny", "--info", info, "--data-root", str(tmp_path / "data"), "--steps", "1",
                 "--out", out, "--device", "cpu"]) == 0
    assert os.path.exists(os.path.join(out, "last.pt"))


class _Payload:
    """What a crafted info file holds: unpickling it calls ``os.system`` (the file a test checks for is the proof)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_an_info_file_that_would_run_code_is_refused(tmp_path):
    """Info files are read by an unpickler that makes only containers, numbers, strings and numpy arrays: a file
    that asks for anything else (here ``os.system``) is refused naming that global, and nothing runs."""
    from stgs.config import STGSConfig
    from stgs.data.nuscenes import NuScenesOccupancy

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pkl"
    with open(evil, "wb") as fh:
        pickle.dump({"infos": _Payload(marker), "metadata": []}, fh)
    cfg = STGSConfig.preset("tiny")
    with pytest.raises(ValueError, match=r"evil\.pkl.*(posix|os)\.system.*refused"):
        NuScenesOccupancy(cfg, str(evil), str(tmp_path))
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4, pickle.HIGHEST_PROTOCOL])
def test_info_files_holding_numpy_arrays_load(tmp_path, protocol):
    """What GaussianFormer's info pickles hold loads as it was written: numpy arrays, scalars and dtypes inside
    dicts, lists and tuples, in the protocols those files use."""
    import collections

    from stgs.data.nuscenes import load_info

    content = {"infos": {"scene-1": [{"lidar2ego": np.eye(4), "timestamp": np.int64(7), "scale": np.float32(0.5),
                                      "dtype": np.dtype("float32"), "tokens": ("a", "b"), "raw": b"\x00\x01",
                                      "ordered": collections.OrderedDict(x=1.0)}]},
               "metadata": [("scene-1", 0)]}
    path = tmp_path / "infos.pkl"
    with open(path, "wb") as fh:
        pickle.dump(content, fh, protocol=protocol)
    got = load_info(str(path))
    frame, want = got["infos"]["scene-1"][0], content["infos"]["scene-1"][0]
    assert np.array_equal(frame["lidar2ego"], want["lidar2ego"]) and frame["lidar2ego"].dtype == np.float64
    assert frame["timestamp"] == 7 and frame["scale"] == np.float32(0.5) and frame["dtype"] == np.dtype("float32")
    assert frame["tokens"] == ("a", "b") and frame["raw"] == b"\x00\x01" and frame["ordered"] == want["ordered"]
    assert got["metadata"] == [("scene-1", 0)]
