"""The occupancy classes (GaussianFormer / SurroundOcc convention on nuScenes)."""

CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "empty",
)
NUM_CLASSES = len(CLASS_NAMES)  # 18
IGNORE = 0  # "others"/noise: masked out of losses and metrics
EMPTY = 17
SEMANTIC = tuple(range(1, 17))  # the classes mIoU averages over
