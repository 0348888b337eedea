"""Camera pose from point and line 2D-3D correspondences.

Solvers (``solvers``), robust estimation (``hybrid_ransac``, ``scoring``) and refinement
(``refine``) are kept apart, PoseLib-style; ``localize`` gathers a query's correspondences.
"""

from .hybrid_ransac import DEFAULT_CONF, Pose, estimate_pose

__all__ = ["DEFAULT_CONF", "Pose", "estimate_pose"]
