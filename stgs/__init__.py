"""ST-GS: spatial-temporal Gaussian splatting for 3D semantic occupancy (the model side).

The model, data, metrics and command line are built on :mod:`stgs_kernels`; see the README for what
exists today.
"""

__version__ = "0.1.0"
