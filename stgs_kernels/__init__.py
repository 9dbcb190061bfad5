"""Device-portable Warp kernels for Gaussian-based 3D occupancy, wrapped as torch ops.

This package knows nothing of the ST-GS model (``stgs``); it can be dropped into any pipeline.
"""

from . import _warp  # noqa: F401  (configures Warp before any kernel module loads)
from ._graphs import clear_cuda_graphs, cuda_graphs
from ._warp import compile_kernels, quiet_warp
from .deform_conv import DeformConv2d, deform_conv2d
from .frames import frame_offsets
from .grid import GridSpec
from .sampling import project_points, sample_multiview
from .sparse_conv import GaussianNeighbours, SubmanifoldConv3d, gaussian_neighbours, submanifold_conv3d
from .splat import splat_gaussians, splat_gaussians_cov
from .splat.reference import quaternion_to_matrix

__version__ = "0.1.0"

__all__ = [
    "GridSpec", "splat_gaussians", "splat_gaussians_cov", "project_points", "sample_multiview",
    "GaussianNeighbours", "gaussian_neighbours", "submanifold_conv3d", "SubmanifoldConv3d",
    "deform_conv2d", "DeformConv2d", "quaternion_to_matrix", "frame_offsets", "compile_kernels", "quiet_warp",
    "cuda_graphs", "clear_cuda_graphs", "__version__",
]
