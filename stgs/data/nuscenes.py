"""nuScenes images with SurroundOcc occupancy labels, read from the files occupancy users already have.

Inputs (the layout GaussianFormer uses):
  - an info pickle (``nuscenes_infos_{train,val}_sweeps_occ.pkl``): ``{"infos": {scene_token: [frame, ...]},
    "metadata": [(scene_token, index), ...]}``; a frame holds ``token``, ``timestamp`` (us), ``occ_path`` and
    ``data[sensor] = {"filename", "calib": {"rotation" (w, x, y, z), "translation", "camera_intrinsic"},
    "pose": {"rotation", "translation"}}`` for ``LIDAR_TOP`` and the six cameras;
  - images under ``data_root`` (``data[cam]["filename"]``);
  - SurroundOcc labels (``occ_path``, relative to ``occ_root``): ``[M, 4]`` int arrays of voxel x, y, z and
    label, densified with 17 = empty.

``lidar2img = inv(ego2global_cam @ cam2ego @ K^-1) @ ego2global_lidar @ lidar2ego``; after augmentation the
image-space affine (resize, crop, flip) is applied to it, so projections stay right.
"""

from __future__ import annotations

import math
import os
import pickle
from typing import Optional, Sequence

import numpy as np
import torch

from stgs.classes import EMPTY

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """The 3 x 3 rotation of the quaternion ``q`` (w, x, y, z), normalised here."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rigid(rotation, translation) -> np.ndarray:
    """The 4 x 4 transform of a quaternion ``rotation`` (w, x, y, z) and a ``translation`` (3)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def sensor2global(sensor: dict) -> np.ndarray:
    """The 4 x 4 sensor-to-global transform of an info file's sensor entry (ego pose after calibration)."""
    return rigid(sensor["pose"]["rotation"], sensor["pose"]["translation"]) @ rigid(
        sensor["calib"]["rotation"], sensor["calib"]["translation"])


def lidar2img(frame: dict, camera: str) -> np.ndarray:
    """The 4 x 4 LiDAR-to-image projection (intrinsics @ extrinsics) of ``camera`` in an info file's ``frame``."""
    cam = frame["data"][camera]
    K = np.eye(4)
    K[:3, :3] = np.asarray(cam["calib"]["camera_intrinsic"], dtype=np.float64)
    img2global = sensor2global(cam) @ np.linalg.inv(K)
    return np.linalg.inv(img2global) @ sensor2global(frame["data"]["LIDAR_TOP"])


def load_labels(path: str, shape=(200, 200, 16)) -> torch.Tensor:
    """SurroundOcc ``[M, 4]`` (x, y, z, label) -> dense ``[X, Y, Z]`` int64 with 17 = empty."""
    try:
        arr = np.load(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read occupancy labels {path}: {e}") from e
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"occupancy labels {path} must be an [M, 4] array, got shape {arr.shape}")
    idx = arr[:, :3].astype(np.int64)
    if (idx < 0).any() or (idx >= np.asarray(shape)).any():
        raise ValueError(f"occupancy labels {path} hold voxel indices outside the grid {shape}")
    dense = np.full(shape, EMPTY, dtype=np.int64)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = arr[:, 3]
    return torch.from_numpy(dense)


def _load_image(path: str):
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.convert("RGB")
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read image {path}: {e}") from e


# what GaussianFormer's / SurroundOcc's info pickles hold: containers, numbers, strings, numpy arrays, scalars and
# dtypes (module, name) -> allowed; anything else a pickle asks for is refused before it can run
_INFO_GLOBALS = {
    ("builtins", name) for name in ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray", "int",
                                    "float", "bool", "complex", "slice", "range")
} | {("collections", "OrderedDict"), ("collections", "defaultdict"), ("_codecs", "encode")} | {
    (module, name) for module in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.numeric", "_frombuffer"),
     ("numpy._core.numeric", "_frombuffer")}


class _InfoUnpickler(pickle.Unpickler):
    """An unpickler that makes only what info files hold (``_INFO_GLOBALS``): a file that asks for anything else
    (a function it would call: how a crafted pickle runs code) is refused naming the global it asked for."""

    def find_class(self, module: str, name: str):
        if (module, name) not in _INFO_GLOBALS:
            raise pickle.UnpicklingError(f"it asks for {module}.{name}, which an info file never holds (refused: "
                                         f"unpickling it could run code)")
        return super().find_class(module, name)


def load_info(path: str):
    """The contents of an info pickle, read by :class:`_InfoUnpickler`: ``ValueError`` naming the file for one that
    cannot be read, or that asks for anything but containers, numbers, strings and numpy arrays."""
    try:
        with open(path, "rb") as fh:
            return _InfoUnpickler(fh).load()
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, KeyError,
            AttributeError, ImportError) as e:
        raise ValueError(f"cannot read info file {path}: {e}") from e


class NuScenesOccupancy(torch.utils.data.Dataset):
    """Map-style dataset of clips (the batch format without B) from nuScenes + SurroundOcc files.

    Args:
        config: an :class:`stgs.STGSConfig` (image_size, num_frames, num_cams = 6).
        info_path: the info pickle; data_root: where image ``filename``s are relative to; occ_root: where
            ``occ_path`` is relative to (default data_root; absolute paths are used as they are).
        train: random augmentation (resize in ``resize_range``, crop, flip, photometric) when True; a fixed
            centred resize + crop otherwise.
        with_labels: read the label file of the current frame.

    A clip ends at a key frame and holds the ``num_frames - 1`` frames before it in the same scene (the first
    frame stands in for missing ones at a scene's start). A missing or corrupt file raises ``ValueError``
    naming it.
    """

    def __init__(self, config, info_path: str, data_root: str, occ_root: Optional[str] = None, train: bool = False,
                 with_labels: bool = True, resize_range=(0.9, 1.1), flip: bool = True, seed: int = 0):
        data = load_info(info_path)
        if not isinstance(data, dict) or "infos" not in data or "metadata" not in data:
            raise ValueError(f"{info_path} is not an occupancy info file (needs 'infos' and 'metadata')")
        if config.num_cams != len(CAMERAS):
            raise ValueError(f"nuScenes has {len(CAMERAS)} cameras; the config expects {config.num_cams}")
        self.config, self.infos = config, data["infos"]
        self.keyframes = sorted((str(s), int(i)) for s, i in data["metadata"])
        self.data_root, self.occ_root = data_root, occ_root or data_root
        self.train, self.with_labels = train, with_labels
        self.resize_range, self.flip = resize_range, flip
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.keyframes)

    def _augmentation(self, W: int, H: int):
        fH, fW = self.config.image_size
        if self.train:
            resize = max(fH / H, fW / W) * float(self.rng.uniform(*self.resize_range))
            flip = bool(self.flip and self.rng.random() < 0.5)
        else:
            resize, flip = max(fH / H, fW / W), False
        nW, nH = int(round(W * resize)), int(round(H * resize))
        x0 = int(self.rng.integers(0, max(0, nW - fW) + 1)) if self.train else max(0, nW - fW) // 2
        y0 = max(0, nH - fH)  # keep the bottom (the road), as GaussianFormer's bot_pct_lim = 0
        photometric = self.rng.uniform(0.8, 1.2, size=3) if self.train else np.ones(3)
        return resize, (nW, nH), (x0, y0), flip, photometric

    def _frame(self, scene: str, index: int, aug_state):
        frame = self.infos[scene][index]
        images, mats = [], []
        fH, fW = self.config.image_size
        for cam in CAMERAS:
            path = frame["data"][cam]["filename"]
            path = path if os.path.isabs(path) else os.path.join(self.data_root, path)
            if not os.path.exists(path):
                raise ValueError(f"missing image {path}")
            im = _load_image(path)
            if aug_state.get(cam) is None:
                aug_state[cam] = self._augmentation(*im.size)
            resize, (nW, nH), (x0, y0), flip, photo = aug_state[cam]
            im = im.resize((nW, nH)).crop((x0, y0, x0 + fW, y0 + fH))
            arr = np.asarray(im, dtype=np.float32) / 255.0
            if flip:
                arr = arr[:, ::-1]
            arr = np.clip(arr * photo[None, None].astype(np.float32), 0.0, 1.0)
            images.append(torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1))
            A = np.eye(4)  # pixel affine: u' = s u - x0 (then u'' = W - u' when flipped)
            A[0, 0] = A[1, 1] = resize
            A[0, 2], A[1, 2] = -x0, -y0
            if flip:
                A = np.array([[-1, 0, fW, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64) @ A
            mats.append(A @ lidar2img(frame, cam))
        pose = sensor2global(frame["data"]["LIDAR_TOP"])
        return (torch.stack(images), torch.tensor(np.stack(mats), dtype=torch.float32),
                torch.tensor(pose, dtype=torch.float32))

    def __getitem__(self, i: int) -> dict:
        scene, index = self.keyframes[i]
        T = self.config.num_frames
        indices = [max(0, index - T + 1 + t) for t in range(T)]
        aug_state: dict = {}  # one augmentation per camera for the whole clip
        frames = [self._frame(scene, j, aug_state) for j in indices]
        item = {"images": torch.stack([f[0] for f in frames]), "lidar2img": torch.stack([f[1] for f in frames]),
                "lidar2global": torch.stack([f[2] for f in frames]), "scene": scene, "frame": index}
        if self.with_labels:
            occ = self.infos[scene][index]["occ_path"]
            occ = occ if os.path.isabs(occ) else os.path.join(self.occ_root, occ)
            if not os.path.exists(occ):
                raise ValueError(f"missing occupancy labels {occ}")
            grid = tuple(int(round((self.config.pc_range[k + 3] - self.config.pc_range[k]) / self.config.voxel_size))
                         for k in range(3))
            item["labels"] = load_labels(occ, grid)
        return item
