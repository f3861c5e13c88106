"""Depth evaluation: the seven standard metrics, the protocols' crops, a dataset evaluator;
the ego-motion figures of frame pairs (:class:`PoseEvaluator`); and a motion field against the
true one (:class:`MotionFieldEvaluator`)."""

from dyna_geom.metrics.depth import METRIC_KEYS, compute_errors, depth_metrics, median
from dyna_geom.metrics.evaluator import DepthEvaluator
from dyna_geom.metrics.motion import MotionFieldEvaluator, motion_field_errors
from dyna_geom.metrics.pose import PoseEvaluator, pose_errors
from dyna_geom.metrics.protocols import (
    GARG_CROP,
    PROTOCOLS,
    cityscapes_crop_mask,
    cityscapes_gt_height,
    evaluation_mask,
    garg_crop_mask,
)

__all__ = [
    "METRIC_KEYS",
    "PROTOCOLS",
    "GARG_CROP",
    "depth_metrics",
    "compute_errors",
    "median",
    "garg_crop_mask",
    "cityscapes_crop_mask",
    "cityscapes_gt_height",
    "evaluation_mask",
    "DepthEvaluator",
    "MotionFieldEvaluator",
    "motion_field_errors",
    "PoseEvaluator",
    "pose_errors",
]
