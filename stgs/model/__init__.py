"""The ST-GS model, one module per part."""

from .attention import GaussianCrossAttention, masked_group_softmax
from .block import SplatHead, STGSBlock
from .encoder import TinyImageEncoder
from .gatf import GTFF, align_points, check_rigid, current_to_history
from .gaussians import GaussianQueries, Gaussians, Refinement, decode
from .gisa import GSFA, GaussianGuidedOffsets, ReferencePoints, ViewGuidedOffsets
from .stgs import STGS

__all__ = [
    "GaussianCrossAttention", "masked_group_softmax", "STGSBlock", "SplatHead", "GTFF", "align_points",
    "check_rigid", "current_to_history", "Gaussians", "GaussianQueries", "Refinement", "decode",
    "GaussianGuidedOffsets", "ViewGuidedOffsets", "GSFA", "ReferencePoints", "STGS", "TinyImageEncoder",
]
