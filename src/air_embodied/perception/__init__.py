"""Perception from observations only (no simulator): the object's point cloud, boxes,
centroid, height, footprint and 2D masks, and rigid registration of new views to the model.

These are the agent's perception tools (paper: "bbox, centroid, 2D mask"); the episode and
every planner take the object's location and size from here, never from the simulator.
"""

from .object import (
    RGBD,
    ObjectEstimate,
    estimate_from_points,
    estimate_object,
    mask_in_view,
    observed_cloud,
    observed_points,
    voxel_downsample,
)
from .registration import (
    Fit,
    ICPConfig,
    RegistrationResult,
    estimate_normals,
    icp_point_to_plane,
    oriented_normals,
    register,
    topple_hypotheses,
)
from .render_check import (
    AcceptPolicy,
    RenderAgreement,
    RenderCheckConfig,
    Verdict,
    check_registration,
    render_agreement,
    tie_axis,
)

__all__ = [
    "AcceptPolicy",
    "Fit",
    "RenderAgreement",
    "RenderCheckConfig",
    "Verdict",
    "check_registration",
    "render_agreement",
    "tie_axis",
    "ICPConfig",
    "ObjectEstimate",
    "RGBD",
    "RegistrationResult",
    "estimate_from_points",
    "estimate_normals",
    "estimate_object",
    "icp_point_to_plane",
    "mask_in_view",
    "observed_cloud",
    "observed_points",
    "oriented_normals",
    "register",
    "topple_hypotheses",
    "voxel_downsample",
]
