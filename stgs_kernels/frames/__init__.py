"""Gaussian frame offsets: points of each Gaussian's frame scaled and rotated by it (:func:`frame_offsets`)."""

from .op import frame_offsets

__all__ = ["frame_offsets"]
