"""The task's feature-metric term (``loss.feature_metric``, Shu et al.): off by default, and
with a weight, a feature autoencoder that trains on its own loss while the objective gets its
features detached; the model file carries it."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import apply_overrides
from dyna_geom.nn import FeatureAutoencoder
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.loader import load_weights

MONO = load_recipe("monodepth2")
DYNA = load_recipe("dyna_depthformer")
ON = ["task.pose_source=ground_truth", "loss.feature_metric=0.5", "model.feature_channels=6"]


def _batch(cfg: Any, n: int = 2) -> dict[str, torch.Tensor]:
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(n)]
    return {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "pose")}


def test_off_by_default_in_both_recipes() -> None:
    for recipe in (MONO, DYNA):
        cfg = recipe.cpu()
        assert cfg.loss.feature_metric == 0.0
        task = recipe.build_task(recipe.smoke())
        assert task.feature_net is None
        assert not any(k.startswith("feature_net") for k in task.state_dict())
        out, _ = task.compute(_batch(recipe.smoke()))
        assert "feature_metric" not in out.terms and "feature_autoencoder" not in out.terms


def test_the_autoencoder_trains_on_its_own_loss_and_the_depth_on_the_term() -> None:
    torch.manual_seed(0)
    cfg = apply_overrides(MONO.smoke(), ON)
    task = MONO.build_task(cfg)
    assert isinstance(task.feature_net, FeatureAutoencoder) and task.feature_net.channels == 6
    batch = _batch(cfg)
    out, _ = task.compute(batch)
    assert float(out.terms["feature_metric"]) > 0 and float(out.terms["feature_autoencoder"]) > 0
    features, autoencoder = task.features(batch["image"][:, 0], [batch["image"][:, 1]])
    assert features is not None and autoencoder is not None
    assert not features[0].requires_grad and not features[1][0].requires_grad
    assert features[0].shape[1] == 6 and features[0].shape[-1] == batch["image"].shape[-1] // 2
    out.loss.backward()
    grads = [p.grad for p in task.feature_net.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0
    # the feature-metric term alone reaches the depth network, not the feature net
    task.zero_grad()
    alone = apply_overrides(cfg, ["loss.photometric=0", "loss.depth_smoothness=0"])
    objective = MONO.build_task(alone).objective
    feats, _ = task.features(batch["image"][:, 0], [batch["image"][:, 1], batch["image"][:, 2]])
    disps = task.disparities(
        batch["image"][:, 0], [batch["image"][:, 1], batch["image"][:, 2]], [], batch["K"]
    )
    depths = [task._to_depth(d, tuple(batch["image"].shape[-2:])) for d in disps]
    poses = [batch["pose"][:, 0], batch["pose"][:, 1]]
    images = [batch["image"][:, 1], batch["image"][:, 2]]
    term = objective(
        batch["image"][:, 0], images, depths, disps, poses, batch["K"], None, None, feats
    )
    term.loss.backward()
    assert all(p.grad is None for p in task.feature_net.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in task.depth_net.parameters())


def test_the_model_file_carries_the_feature_net() -> None:
    cfg = apply_overrides(MONO.smoke(), ON)
    trained = MONO.build_task(cfg)
    state = {"model": trained.state_dict(), "step": 7}
    assert any(k.startswith("feature_net.") for k in state["model"])
    fresh = MONO.build_task(cfg)
    load_weights(fresh, state, "model.pt", "monodepth2")
    assert fresh.feature_net is not None and fresh.step == 7
    for a, b in zip(fresh.feature_net.parameters(), trained.feature_net.parameters()):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="does not match"):
        load_weights(MONO.build_task(MONO.smoke()), state, "model.pt", "monodepth2")
