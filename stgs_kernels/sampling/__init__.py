"""Multi-camera multi-scale deformable sampling with the projection fused in, forward and backward."""

from .op import check_cameras, flatten_levels, project_points, sample_locations, sample_multiview
from .plan import SamplePlan, override_sample_plan, plan_sample

__all__ = ["project_points", "sample_multiview", "sample_locations", "flatten_levels", "check_cameras",
           "SamplePlan", "plan_sample", "override_sample_plan"]
