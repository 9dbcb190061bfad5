"""ST-GS: spatial-temporal Gaussian splatting for 3D semantic occupancy (the model side).

The model, data, metrics and command line are built on :mod:`stgs_kernels`; see the README for what
exists today.
"""

__version__ = "0.1.0"

from .config import STGSConfig  # noqa: E402
from .model import STGS  # noqa: E402
from .streaming import StreamingSTGS, load_checkpoint, save_checkpoint  # noqa: E402

__all__ = ["STGSConfig", "STGS", "StreamingSTGS", "save_checkpoint", "load_checkpoint", "__version__"]
