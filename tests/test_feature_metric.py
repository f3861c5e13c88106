"""The feature-metric loss (Shu et al., ECCV 2020): its two regularisers by hand and as
properties, the per-pixel error, the autoencoder's loss and network, and the objective's term
(the warp of features: zero at the true depth of a known shift, larger away from it)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import make_image
from hypothesis import given, settings
from hypothesis import strategies as st

from dyna_geom.losses import (
    convergent_loss,
    discriminative_loss,
    feature_autoencoder_loss,
    feature_error,
)
from dyna_geom.nn import FeatureAutoencoder
from dyna_geom.objective import LossWeights, feature_metric_term, self_supervised_objective

FLAT = torch.zeros(1, 3, 6, 7, dtype=torch.float64)


# ---------------------------------------------------------------- the two regularisers
def test_discriminative_by_hand_and_the_edge_weight() -> None:
    x = torch.arange(7.0, dtype=torch.float64)
    ramp = (3 * x).expand(1, 2, 6, 7)  # |d/dx| = 3 in both channels, d/dy = 0
    assert float(discriminative_loss(ramp, FLAT)) == pytest.approx(-3.0)
    # an image step of 1 between every pair of columns down-weights x by exp(-1)
    stripes = (x % 2).expand(1, 3, 6, 7).contiguous()
    assert float(discriminative_loss(ramp, stripes)) == pytest.approx(-3.0 * torch.e**-1)


def test_convergent_by_hand() -> None:
    x = torch.arange(7.0, dtype=torch.float64)
    quadratic = (x**2).expand(1, 1, 6, 7)  # second difference 2 along x, none across
    assert float(convergent_loss(quadratic, FLAT)) == pytest.approx(2.0)


def _literal(f: torch.Tensor, img: torch.Tensor, order: int) -> float:
    """Shu et al.'s two terms written out pixel by pixel (forward differences, each direction
    averaged over its own differences; channel means of |grad phi| and of |grad I|)."""
    _, C, H, W = f.shape

    def d(t: torch.Tensor, c: int, y: int, x: int, path: str) -> float:
        if not path:
            return float(t[0, c, y, x])
        step = path[0]
        dy, dx = (1, 0) if step == "y" else (0, 1)
        return d(t, c, y, x, path[1:]) - d(t, c, y + dy, x + dx, path[1:])

    def term(path: str) -> float:
        ny, nx = H - path.count("y"), W - path.count("x")
        total = 0.0
        for y in range(ny):
            for x in range(nx):
                phi = sum(abs(d(f, c, y, x, path)) for c in range(C)) / C
                edge = sum(abs(d(img, c, y, x, path)) for c in range(3)) / 3
                total += phi * math.exp(-edge)
        return total / (ny * nx)

    if order == 1:
        return -(term("x") + term("y"))
    return term("xx") + term("xy") + term("yy")


def test_both_terms_match_their_formulas_pixel_by_pixel() -> None:
    g = torch.Generator().manual_seed(3)
    f = torch.randn(1, 2, 5, 6, generator=g, dtype=torch.float64)
    img = make_image(1, 3, 5, 6, seed=4)
    assert float(discriminative_loss(f, img)) == pytest.approx(_literal(f, img, 1), rel=1e-12)
    assert float(convergent_loss(f, img)) == pytest.approx(_literal(f, img, 2), rel=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    a=st.floats(-5, 5),
    b=st.floats(-5, 5),
    c=st.floats(-5, 5),
    seed=st.integers(0, 2**16),
)
def test_convergent_is_zero_on_affine_features_and_discriminative_never_positive(
    a: float, b: float, c: float, seed: int
) -> None:
    v, u = torch.meshgrid(torch.arange(6.0).double(), torch.arange(7.0).double(), indexing="ij")
    plane = (a * u + b * v + c).expand(2, 3, 6, 7)
    image = make_image(2, 3, 6, 7, seed=seed)
    assert float(convergent_loss(plane, image)) == pytest.approx(0.0, abs=1e-9)
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(2, 4, 6, 7, generator=g, dtype=torch.float64)
    assert float(discriminative_loss(features, image)) <= 0.0
    assert float(convergent_loss(features, image)) >= 0.0


@pytest.mark.parametrize("term", [discriminative_loss, convergent_loss])
def test_regularisers_gradcheck_and_leave_the_guide_alone(term) -> None:  # type: ignore[no-untyped-def]
    features = torch.randn(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    image = make_image(1, 3, 5, 6).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: term(f, image), (features,))
    term(features, image).backward()
    assert image.grad is None


def test_regulariser_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="image"):
        discriminative_loss(torch.zeros(1, 2, 6, 7), torch.zeros(1, 1, 6, 7))
    with pytest.raises(ValueError, match="features"):
        convergent_loss(torch.zeros(1, 2, 2, 7), torch.zeros(1, 3, 2, 7))
    with pytest.raises(ValueError, match="image"):
        convergent_loss(torch.zeros(1, 2, 6, 7), torch.zeros(1, 3, 5, 7))


# ---------------------------------------------------------------- error and autoencoder loss
def test_feature_error_by_hand_and_its_errors() -> None:
    a = torch.tensor([1.0, 2.0, -1.0]).view(1, 3, 1, 1)
    b = torch.tensor([0.0, 4.0, -1.0]).view(1, 3, 1, 1)
    assert float(feature_error(a, b)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="target"):
        feature_error(a, b[:, :2])
    with pytest.raises(ValueError, match="warped"):
        feature_error(a[0], b)


def test_autoencoder_loss_is_the_reconstruction_plus_the_weighted_regularisers() -> None:
    image = make_image(2, 3, 8, 12, dtype=torch.float32)
    g = torch.Generator().manual_seed(1)
    features = torch.randn(2, 4, 4, 6, generator=g)
    reconstruction = torch.rand(2, 3, 4, 6, generator=g)
    guide = torch.nn.functional.interpolate(image, size=(4, 6), mode="area")
    rec = feature_autoencoder_loss(reconstruction, image, features, 0.0, 0.0)
    both = feature_autoencoder_loss(reconstruction, image, features, 0.5, 2.0)
    expected = (
        rec + 0.5 * discriminative_loss(features, guide) + 2.0 * convergent_loss(features, guide)
    )
    torch.testing.assert_close(both, expected)
    perfect = feature_autoencoder_loss(guide, image, torch.zeros_like(features))
    assert float(perfect) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="image"):
        feature_autoencoder_loss(reconstruction, image[:, :1], features)


# ---------------------------------------------------------------- the network
def test_autoencoder_shapes_bounds_batches_and_errors() -> None:
    torch.manual_seed(0)
    net = FeatureAutoencoder(channels=6, width=4).eval()
    image = torch.rand(3, 3, 16, 24)
    features, reconstruction = net(image)
    assert features.shape == (3, 6, 8, 12) and reconstruction.shape == (3, 3, 8, 12)
    assert features.abs().max() < 1 and 0 <= reconstruction.min() <= reconstruction.max() <= 1
    one = net.encode(image[1:2])
    torch.testing.assert_close(one, features[1:2], atol=1e-6, rtol=1e-5)
    assert "channels=6, width=4" in repr(net)
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.rand(1, 3, 15, 24))
    with pytest.raises(ValueError, match="image"):
        net(torch.rand(1, 1, 16, 24))
    with pytest.raises(ValueError, match="channels and width"):
        FeatureAutoencoder(channels=0)


def test_the_autoencoder_learns_to_reconstruct() -> None:
    torch.manual_seed(0)
    net = FeatureAutoencoder(channels=8, width=8)
    image = make_image(4, 3, 16, 32, dtype=torch.float32)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        features, reconstruction = net(image)
        loss = feature_autoencoder_loss(reconstruction, image, features)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


# ---------------------------------------------------------------- the objective's term
def _shifted_scene() -> tuple[
    torch.Tensor, list[torch.Tensor], torch.Tensor, list[torch.Tensor], torch.Tensor
]:
    """A fronto-parallel plane at 10 m seen by a camera that steps 1 px (at the features' half
    resolution) to either side: target features, the two sources' (shifted by one column each
    way, so that every target pixel is seen validly by one of them), the depth and the poses."""
    B, H, W, Z = 2, 16, 24, 10.0
    K = torch.tensor([[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    K = K.expand(B, 3, 3).double()
    poses = []
    for sign in (1.0, -1.0):
        pose = torch.eye(4, dtype=torch.float64).expand(B, 4, 4).clone()
        pose[:, 0, 3] = sign * Z / 10.0  # u_src = u_tgt + fx * tx / Z, fx = 10 at half size
        poses.append(pose)
    g = torch.Generator().manual_seed(0)
    full = torch.rand(B, 5, H // 2, W // 2 + 2, generator=g, dtype=torch.float64)
    # source a: src[u + 1] = tgt[u]; source b: src[u - 1] = tgt[u]
    tgt, sources = full[..., 1:-1], [full[..., :-2], full[..., 2:]]
    depth = torch.full((B, 1, H, W), Z, dtype=torch.float64)
    return tgt, sources, depth, poses, K


def test_the_term_vanishes_at_the_true_depth_and_grows_away_from_it() -> None:
    tgt, src, depth, pose, K = _shifted_scene()
    none = [None, None]
    at_truth = feature_metric_term(tgt, src, depth, pose, K, none, use_automask=False)
    assert float(at_truth) == pytest.approx(0.0, abs=1e-9)
    for wrong in (0.5, 2.0):
        off = feature_metric_term(tgt, src, wrong * depth, pose, K, none, False)
        assert float(off) > 0.05
    # the auto-mask: where the un-warped sources fit better (here: perfectly, a scene that
    # moves with the camera), a pixel does not count
    co_moving = [tgt, tgt]
    assert float(feature_metric_term(tgt, co_moving, depth, pose, K, none, False)) > 0.05
    assert float(feature_metric_term(tgt, co_moving, depth, pose, K, none)) == 0.0


def test_the_term_teaches_the_depth() -> None:
    tgt, src, depth, pose, K = _shifted_scene()
    depth = (1.3 * depth).requires_grad_(True)
    feature_metric_term(tgt, src, depth, pose, K, [None, None], use_automask=False).backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0


def test_the_term_checks_its_sources() -> None:
    tgt, src, depth, pose, K = _shifted_scene()
    with pytest.raises(ValueError, match="one entry per pose"):
        feature_metric_term(tgt, src, depth, pose[:1], K, [None])
    with pytest.raises(ValueError, match="features_src must match"):
        feature_metric_term(tgt, [s[:, :2] for s in src], depth, pose, K, [None, None])


def test_the_objective_adds_the_weighted_term() -> None:
    tgt_f, src_f, depth, pose, K = _shifted_scene()
    image = make_image(2, 3, 16, 24)
    sources = [make_image(2, 3, 16, 24, seed=s) for s in (1, 2)]
    disp = 1.0 / (1.3 * depth)
    args = (image, sources, [1.3 * depth], [disp], pose, K)
    plain = self_supervised_objective(*args)
    assert "feature_metric" not in plain.terms
    features = (tgt_f, src_f)
    off = self_supervised_objective(*args, features=features)
    torch.testing.assert_close(off.loss, plain.loss)  # weight 0 by default: measured only
    on = self_supervised_objective(
        *args, weights=LossWeights(feature_metric=0.5), features=features
    )
    term = feature_metric_term(tgt_f, src_f, 1.3 * depth, pose, K, [None, None])
    torch.testing.assert_close(on.terms["feature_metric"], term)
    torch.testing.assert_close(on.loss, plain.loss + 0.5 * term)
