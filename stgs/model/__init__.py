"""The ST-GS model, one module per part (being built; see the issues)."""

from .block import SplatHead, STGSBlock
from .gaussians import GaussianQueries, Gaussians, Refinement, decode
from .attention import GaussianCrossAttention, masked_group_softmax
from .gatf import GTFF, align_points, check_rigid, current_to_history
from .gisa import GSFA, GaussianGuidedOffsets, ReferencePoints, ViewGuidedOffsets

__all__ = ["GaussianGuidedOffsets", "ViewGuidedOffsets", "GSFA", "ReferencePoints", "GTFF", "align_points",
           "check_rigid", "current_to_history", "GaussianCrossAttention", "masked_group_softmax",
           "STGSBlock", "SplatHead", "GaussianQueries", "Gaussians", "Refinement", "decode"]
