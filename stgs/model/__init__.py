"""The ST-GS model, one module per part (being built; see the issues)."""

from .gisa import GSFA, GaussianGuidedOffsets, ReferencePoints, ViewGuidedOffsets

__all__ = ["GaussianGuidedOffsets", "ViewGuidedOffsets", "GSFA", "ReferencePoints"]
