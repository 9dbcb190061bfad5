"""Modulated deformable 2D convolution (DCNv2), forward and backward, in the layout of torchvision's."""

from .op import DeformConv2d, deform_conv2d
from .plan import DeformConvPlan, override_deform_conv_plan, plan_deform_conv

__all__ = ["deform_conv2d", "DeformConv2d", "DeformConvPlan", "plan_deform_conv", "override_deform_conv_plan"]
