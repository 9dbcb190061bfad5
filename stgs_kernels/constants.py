"""Numbers shared by the kernels, their torch ops and the pure-torch references (each defined once here)."""

import math

# splatting
# 1 - o*g is clamped to at least this before its log, so a fully opaque Gaussian at its own centre leaves a
# finite log-transmittance (and gradient)
LOG_CLAMP = 1.0e-6
# voxels whose summed probability density is at or below this get uniform semantics (as GaussianFormer-2)
PROB_EPS = 1.0e-9
# (2 pi)^-3/2, the normaliser of a 3D Gaussian density besides |Sigma|^-1/2
GAUSS_NORM_3D = (2.0 * math.pi) ** -1.5
# scales are clamped to [MIN_SCALE (the default of ``min_scale``), MAX_SCALE] metres: 1 / s^2 stays a normal
# float32 number, and a Gaussian of MAX_SCALE is already flat (g ~ 1) over any grid a float32 centre resolves
MIN_SCALE = 1.0e-4
MAX_SCALE = 1.0e6
# quaternions shorter than this are read as the identity rotation
QUAT_EPS = 1.0e-12

# sampling
# smallest depth in front of a camera that counts as visible (GaussianFormer's and Sparse4D's 1e-5)
DEPTH_EPS = 1.0e-5
# how the sampling kernels locate a sample: project a 3D point into the cameras, or take given (u, v)
LOCATE_PROJECT = 0
LOCATE_GIVEN = 1
