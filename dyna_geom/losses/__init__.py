"""The self-supervised objective: photometric error, minimum reprojection with auto-masking
and warp validity, edge-aware smoothness and motion-field sparsity.

The paper's total loss is ``1 * L_p + 0.01 * L_st + 0.001 * L_sd + 0.01 * L_sp``:

- ``L_p``: :func:`photometric_error` per source, then :func:`min_reprojection` (auto-mask and
  validity), reduced with :func:`masked_mean`;
- ``L_st``: :func:`motion_smoothness` of the residual motion field;
- ``L_sd``: :func:`edge_aware_smoothness` of the disparity (or, beyond the paper,
  :func:`second_order_smoothness`);
- ``L_sp``: :func:`group_sparsity` of the residual motion field.

Beyond the paper, the depth gates (:mod:`dyna_geom.losses.gates`) decide which pixels may teach
the depth (:func:`gate_depth`, :func:`outlier_gate`, :func:`field_gate`, :func:`order_gate`, :func:`infinity_gate`,
:func:`ground_plane_gate`) and give the gated ones
a depth (:func:`ground_contact_loss`); the feature-metric terms (:mod:`dyna_geom.losses.feature_metric`,
Shu et al.) measure the reprojection between learnt feature maps (:func:`feature_error`) and
train them (:func:`feature_autoencoder_loss`, :func:`discriminative_loss`, :func:`convergent_loss`).
"""

from dyna_geom.losses.feature_metric import (
    convergent_loss,
    discriminative_loss,
    feature_autoencoder_loss,
    feature_error,
)
from dyna_geom.losses.gates import (
    MAD_TO_STD,
    below_ground_loss,
    field_gate,
    gate_depth,
    ground_contact_loss,
    ground_plane_bound,
    ground_plane_gate,
    infinity_gate,
    order_gate,
    outlier_gate,
    road_gate,
    spread_gate,
)
from dyna_geom.losses.photometric import (
    DSSIM,
    SSIM_C1,
    SSIM_C2,
    PhotometricError,
    dssim,
    photometric_error,
)
from dyna_geom.losses.reprojection import MinReprojection, automask, masked_mean, min_reprojection
from dyna_geom.losses.smoothness import (
    EdgeAwareSmoothness,
    MotionSmoothness,
    edge_aware_smoothness,
    motion_smoothness,
    second_order_smoothness,
)
from dyna_geom.losses.sparsity import GroupSparsity, group_sparsity, normalize_motion
from dyna_geom.losses.supervised import SILogLoss, silog_loss

__all__ = [
    "dssim",
    "photometric_error",
    "min_reprojection",
    "automask",
    "masked_mean",
    "edge_aware_smoothness",
    "second_order_smoothness",
    "motion_smoothness",
    "group_sparsity",
    "normalize_motion",
    "silog_loss",
    "gate_depth",
    "outlier_gate",
    "field_gate",
    "order_gate",
    "infinity_gate",
    "ground_plane_gate",
    "ground_plane_bound",
    "road_gate",
    "spread_gate",
    "ground_contact_loss",
    "below_ground_loss",
    "feature_error",
    "feature_autoencoder_loss",
    "discriminative_loss",
    "convergent_loss",
    "MAD_TO_STD",
    "SILogLoss",
    "DSSIM",
    "PhotometricError",
    "MinReprojection",
    "EdgeAwareSmoothness",
    "MotionSmoothness",
    "GroupSparsity",
    "SSIM_C1",
    "SSIM_C2",
]
