"""The composed objective: right on true geometry, never a zero-loss degenerate state, errors."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.data import SyntheticScenes
from dyna_geom.objective import LossWeights, SelfSupervisedObjective, self_supervised_objective


@pytest.fixture(scope="module")
def item() -> dict[str, torch.Tensor]:
    ds = SyntheticScenes("val", height=64, width=96, frame_ids=(0, -1, 1), length=2)
    its = [ds[i] for i in range(2)]
    return {
        k: torch.stack([it[k] for it in its]) for k in ("image", "K", "depth", "pose", "motion")
    }


def _args(item: dict[str, torch.Tensor], depth: torch.Tensor) -> dict:
    return dict(
        image_tgt=item["image"][:, 0],
        images_src=[item["image"][:, 1], item["image"][:, 2]],
        depths=[depth],
        disps=[1.0 / depth],
        src_T_tgt=[item["pose"][:, 0], item["pose"][:, 1]],
        K=item["K"],
    )


def _true_depth(item: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.where(item["depth"] > 0, item["depth"], torch.full_like(item["depth"], 80.0))


def test_true_geometry_beats_wrong_depth_and_motion_helps(item) -> None:
    depth = _true_depth(item)
    motions = [item["motion"][:, 0], item["motion"][:, 1]]
    true = self_supervised_objective(**_args(item, depth), motions=motions, use_automask=False)
    rigid = self_supervised_objective(**_args(item, depth), use_automask=False)
    wrong = self_supervised_objective(
        **_args(item, depth * 0.5), motions=motions, use_automask=False
    )
    assert true.terms["photometric"] < 0.75 * wrong.terms["photometric"]
    assert true.terms["photometric"] < rigid.terms["photometric"]  # the object motion is real
    assert true.mask.shape == (2, 1, 64, 96) and true.mask.dtype == torch.bool
    assert len(true.warped) == 2 and true.warped[0].shape == (2, 3, 64, 96)


def test_weights_and_terms(item) -> None:
    depth = _true_depth(item)
    m = [0.1 * torch.randn(2, 3, 64, 96), None]
    out = self_supervised_objective(**_args(item, depth), motions=m)
    w = LossWeights()
    expected = (
        w.photometric * out.terms["photometric"]
        + w.depth_smoothness * out.terms["depth_smoothness"]
        + w.motion_smoothness * out.terms["motion_smoothness"]
        + w.sparsity * out.terms["sparsity"]
    )
    torch.testing.assert_close(out.loss.detach(), expected)
    assert out.terms["sparsity"] > 0 and out.terms["motion_smoothness"] > 0
    rigid = self_supervised_objective(**_args(item, depth))
    assert rigid.terms["sparsity"] == 0 and rigid.terms["motion_smoothness"] == 0


def test_degenerate_all_invalid_state_keeps_a_gradient(item) -> None:
    """Depth so small and a pose so large that every sample leaves the image: the loss must
    not drop to zero (which would trap training), and the depth must get a gradient."""
    depth = torch.full_like(item["depth"], 0.2).requires_grad_(True)
    args = _args(item, depth)
    far = torch.eye(4).expand(2, 4, 4).clone()
    far[:, 0, 3] = 5.0  # 5 m sideways at 0.2 m depth: everything projects far outside
    args["src_T_tgt"] = [far, far]
    out = self_supervised_objective(**args, use_automask=False)
    assert out.loss > 0.01
    out.loss.backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0


def test_multiscale_and_module(item) -> None:
    depth = _true_depth(item)
    args = _args(item, depth)
    half = torch.nn.functional.avg_pool2d(1.0 / depth, 2)
    args["depths"], args["disps"] = [depth, depth], [1.0 / depth, half]
    out = SelfSupervisedObjective()(**args)
    assert torch.isfinite(out.loss)
    assert "weights=LossWeights" in repr(SelfSupervisedObjective())
    with pytest.raises(ValueError, match="smoothness"):
        SelfSupervisedObjective(smoothness="cubic")


def test_errors(item) -> None:
    depth = _true_depth(item)
    args = _args(item, depth)
    with pytest.raises(ValueError, match="at least one source"):
        self_supervised_objective(**{**args, "images_src": [], "src_T_tgt": []})
    with pytest.raises(ValueError, match="one pose per source"):
        self_supervised_objective(**{**args, "src_T_tgt": args["src_T_tgt"][:1]})
    with pytest.raises(ValueError, match="equal length"):
        self_supervised_objective(**{**args, "disps": []})
    with pytest.raises(ValueError, match="one entry per source"):
        self_supervised_objective(**args, motions=[None])
