"""The composed objective: right on true geometry, never a zero-loss degenerate state, errors;
the scale averaging and the term weights against a hand computation from the public layers."""

from __future__ import annotations

import functools
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from dyna_geom.data import SyntheticScenes
from dyna_geom.losses import (
    edge_aware_smoothness,
    group_sparsity,
    masked_mean,
    min_reprojection,
    motion_smoothness,
    photometric_error,
    second_order_smoothness,
)
from dyna_geom.objective import LossWeights, SelfSupervisedObjective, self_supervised_objective
from dyna_geom.warping import warp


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


# ---------------------------------------------------------------- against a hand computation
_TERMS = ("photometric", "depth_smoothness", "motion_smoothness", "sparsity")


def _multiscale_args(item: dict[str, torch.Tensor]) -> dict:
    """Three scales whose depths differ (so their photometric terms differ), disparities at
    their own resolutions, and a different motion field for each source; float64."""
    g = torch.Generator().manual_seed(0)
    depth = _true_depth(item).double()
    depths = [depth, depth * 1.25, depth * 0.8]
    disps = [1.0 / d if s == 0 else F.avg_pool2d(1.0 / d, 2**s) for s, d in enumerate(depths)]
    return dict(
        image_tgt=item["image"][:, 0].double(),
        images_src=[item["image"][:, 1].double(), item["image"][:, 2].double()],
        depths=depths,
        disps=disps,
        src_T_tgt=[item["pose"][:, 0].double(), item["pose"][:, 1].double()],
        K=item["K"].double(),
        motions=[
            item["motion"][:, 0].double() + 0.05 * torch.randn(2, 3, 64, 96, generator=g).double(),
            0.1 * torch.randn(2, 3, 64, 96, generator=g).double(),
        ],
    )


def _by_hand(
    args: dict,
) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Per-scale photometric and depth-smoothness terms, and the source-averaged motion terms,
    written out from the public layers as the objective's docstring describes them."""
    tgt, srcs, motions = args["image_tgt"], args["images_src"], args["motions"]
    identity = torch.cat([photometric_error(src, tgt) for src in srcs], 1)
    photo, smooth = [], []
    for s, (depth, disp) in enumerate(zip(args["depths"], args["disps"])):
        pairs = [
            warp(src, depth, T, args["K"], motion=m)
            for src, T, m in zip(srcs, args["src_T_tgt"], motions)
        ]
        error = torch.cat([photometric_error(w, tgt) for w, _ in pairs], 1)
        valid = torch.cat([v for _, v in pairs], 1)
        per_pixel, mask = min_reprojection(error, identity, valid)
        # a pixel valid in no source falls back to the unmasked minimum (documented)
        seen = valid.any(1, keepdim=True)
        fallback, fallback_mask = min_reprojection(error, identity)
        per_pixel = torch.where(seen, per_pixel, fallback)
        mask = torch.where(seen, mask, fallback_mask)
        photo.append(masked_mean(per_pixel, mask))
        guide = (
            tgt
            if s == 0
            else F.interpolate(tgt, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        )
        smooth.append(edge_aware_smoothness(disp, guide) / 2**s)
    L_st = torch.stack([motion_smoothness(m, args["depths"][0]) for m in motions]).mean()
    L_sp = torch.stack([group_sparsity(m) for m in motions]).mean()
    return photo, smooth, L_st, L_sp


def test_multiscale_terms_are_the_mean_of_the_per_scale_losses(item) -> None:
    args = _multiscale_args(item)
    photo, smooth, L_st, L_sp = _by_hand(args)
    # the scales really differ, so a sum, scale 0 alone or a wrong divisor would show
    assert len({round(float(p), 6) for p in photo}) == 3
    assert len({round(float(d), 9) for d in smooth}) == 3
    weights = LossWeights(
        photometric=1.0, motion_smoothness=0.3, depth_smoothness=0.2, sparsity=0.7
    )
    out = self_supervised_objective(**args, weights=weights)
    exact = dict(rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(out.terms["photometric"], torch.stack(photo).mean(), **exact)
    torch.testing.assert_close(out.terms["depth_smoothness"], torch.stack(smooth).mean(), **exact)
    torch.testing.assert_close(out.terms["motion_smoothness"], L_st, **exact)
    torch.testing.assert_close(out.terms["sparsity"], L_sp, **exact)
    expected = (
        1.0 * torch.stack(photo).mean() + 0.2 * torch.stack(smooth).mean() + 0.3 * L_st + 0.7 * L_sp
    )
    torch.testing.assert_close(out.loss.detach(), expected, **exact)
    # the module gives the same
    module = SelfSupervisedObjective(weights=weights)(**args)
    torch.testing.assert_close(module.loss, out.loss, **exact)


def test_the_second_order_form_smooths_each_scale_with_second_differences(item) -> None:
    """``smoothness="second_order"``: the depth-smoothness term is the mean over the scales of
    :func:`second_order_smoothness` of that scale's disparity / ``2**s``; the photometric term
    is unchanged."""
    args = _multiscale_args(item)
    tgt = args["image_tgt"]
    want = []
    for s, disp in enumerate(args["disps"]):
        guide = F.interpolate(tgt, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        want.append(second_order_smoothness(disp, tgt if s == 0 else guide) / 2**s)
    out = self_supervised_objective(**args, smoothness="second_order")
    exact = dict(rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(out.terms["depth_smoothness"], torch.stack(want).mean(), **exact)
    first = self_supervised_objective(**args)
    torch.testing.assert_close(out.terms["photometric"], first.terms["photometric"], **exact)
    assert not torch.allclose(out.terms["depth_smoothness"], first.terms["depth_smoothness"])
    module = SelfSupervisedObjective(smoothness="second_order")(**args)
    torch.testing.assert_close(module.loss, out.loss, **exact)
    with pytest.raises(
        ValueError,
        match="smoothness must be one of 'monodepth2', 'squared', 'second_order', got 'cubic'",
    ):
        self_supervised_objective(**args, smoothness="cubic")


@pytest.mark.parametrize("name", _TERMS)
def test_doubling_a_weight_adds_that_term_and_zero_removes_it(item, name: str) -> None:
    args = _multiscale_args(item)
    base = LossWeights()
    out = self_supervised_objective(**args, weights=base)
    weighted = getattr(base, name) * out.terms[name]
    assert weighted > 0  # every term is present, so removing one changes the loss
    doubled = self_supervised_objective(
        **args, weights=replace(base, **{name: 2 * getattr(base, name)})
    )
    torch.testing.assert_close(doubled.loss - out.loss, weighted, rtol=1e-9, atol=1e-15)
    for other in _TERMS:  # the terms themselves do not depend on the weights
        torch.testing.assert_close(doubled.terms[other], out.terms[other], rtol=0, atol=0)
    removed = self_supervised_objective(**args, weights=replace(base, **{name: 0.0}))
    rest = sum(getattr(base, t) * out.terms[t] for t in _TERMS if t != name)
    torch.testing.assert_close(removed.loss, rest, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(out.loss - removed.loss, weighted, rtol=1e-9, atol=1e-15)


def _coarse_term_by_hand(item, depth, motions, k: int) -> torch.Tensor:
    """The min-reprojection term at image level ``k`` from the public layers."""
    H, W = item["image"].shape[-2:]
    size = (H >> k, W >> k)
    area = functools.partial(F.interpolate, size=size, mode="area")
    tgt = area(item["image"][:, 0])
    srcs = [area(item["image"][:, 1]), area(item["image"][:, 2])]
    K = item["K"].clone()
    s = 1.0 / 2**k
    K[:, :2, :2] *= s
    K[:, :2, 2] = (K[:, :2, 2] + 0.5) * s - 0.5
    errors, valids = [], []
    for src, T, m in zip(srcs, (item["pose"][:, 0], item["pose"][:, 1]), motions):
        warped, valid = warp(src, area(depth), T, K, motion=area(m))
        errors.append(photometric_error(warped, tgt))
        valids.append(valid)
    identity = torch.cat([photometric_error(src, tgt) for src in srcs], 1)
    per_pixel, mask = min_reprojection(torch.cat(errors, 1), identity, torch.cat(valids, 1))
    return masked_mean(per_pixel, mask)


def test_pyramid_levels_add_the_coarse_terms_to_the_mean(item) -> None:
    depth = _true_depth(item)
    motions = [item["motion"][:, 0] * 0.5, item["motion"][:, 1] * 0.5]
    base = self_supervised_objective(**_args(item, depth), motions=motions)
    out = self_supervised_objective(**_args(item, depth), motions=motions, pyramid_levels=2)
    coarse = [_coarse_term_by_hand(item, depth, motions, k) for k in (1, 2)]
    expected = (base.terms["photometric"] + coarse[0] + coarse[1]) / 3
    torch.testing.assert_close(out.terms["photometric"], expected, rtol=1e-5, atol=1e-7)
    # only the photometric term changes
    for key in ("depth_smoothness", "motion_smoothness", "sparsity", "counted"):
        torch.testing.assert_close(out.terms[key], base.terms[key])
    with pytest.raises(ValueError, match="pyramid_levels"):
        SelfSupervisedObjective(pyramid_levels=-1)


def test_pyramid_levels_reach_a_displacement_the_full_level_cannot() -> None:
    """A textured plane shifted by 6 px: the gradient of the photometric term in a constant
    lateral field points toward the true shift on the pyramid, on average over pixels."""
    torch.manual_seed(0)
    from skimage import data as skdata

    img = torch.from_numpy(skdata.brick()[:64, :224].astype("float32") / 255.0)
    img = img.expand(1, 3, 64, 224).contiguous()
    depth = torch.full((1, 1, 64, 224), 10.0)
    K = torch.tensor([[[100.0, 0.0, 111.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]]])
    T = torch.eye(4).unsqueeze(0)
    src = torch.roll(img, shifts=-6, dims=-1)  # x_src = x_tgt - 6 px: motion -0.6 m in x
    grads = {}
    for levels in (0, 3):
        field = torch.zeros(1, 3, 1, 1, requires_grad=True)
        motion = field.expand(1, 3, 64, 224)
        out = self_supervised_objective(
            img, [src], [depth], [1.0 / depth], [T], K, [motion], use_automask=False,
            pyramid_levels=levels,
        )  # fmt: skip
        (g,) = torch.autograd.grad(out.loss, field)
        grads[levels] = g[0, 0, 0, 0].item()
    # the right direction decreases x (motion -true_shift): a descent step is -grad
    assert grads[3] > 0 and abs(grads[3]) > abs(grads[0])


def _two_pass_photometric(item, depth, motions, use_automask):
    """The scale-0 photometric term as the objective computed it before the one-pass minimum
    (commit 2e8a16e): min over the valid sources, then a second unmasked minimum for the pixels
    no source sees, merged with two ``where``; the minima with ``torch.min`` (indices)."""
    args = _args(item, depth)
    tgt, srcs = args["image_tgt"], args["images_src"]
    errors, valids = [], []
    for src, T, m in zip(srcs, args["src_T_tgt"], motions):
        warped, valid = warp(src, depth, T, args["K"], motion=m)
        errors.append(photometric_error(warped, tgt))
        valids.append(valid)
    error, valid = torch.cat(errors, 1), torch.cat(valids, 1)
    identity = torch.cat([photometric_error(s, tgt) for s in srcs], 1) if use_automask else None

    def min_reproj(err, ok):
        big = torch.finfo(err.dtype).max
        best = (err if ok is None else torch.where(ok, err, big)).min(1, keepdim=True).values
        mask = torch.ones_like(best, dtype=torch.bool) if ok is None else ok.any(1, keepdim=True)
        if identity is not None:
            mask = mask & (best < identity.min(1, keepdim=True).values + 1e-5)
        return torch.where(mask, best, torch.zeros(())), mask

    per_pixel, mask = min_reproj(error, valid)
    fallback, fallback_mask = min_reproj(error, None)
    seen = valid.any(1, keepdim=True)
    per_pixel = torch.where(seen, per_pixel, fallback)
    mask = torch.where(seen, mask, fallback_mask)
    return masked_mean(per_pixel, mask), mask


@pytest.mark.parametrize("use_automask", [True, False])
def test_one_pass_minimum_equals_the_two_pass_fallback(item, use_automask: bool) -> None:
    """The objective's single minimum over "valid sources, or all where none is valid" gives
    the loss, mask and gradients (depth, motion) of the former two-pass formulation, on a depth
    and pose for which some pixels are valid in one source, some in both and some in none."""
    depth0 = _true_depth(item).double()
    # a near band of rows: the first source (moved 2 m sideways) sees it outside the image,
    # the second (which drives forward past it) behind its camera; nearer pixels leave the
    # first source's image alone
    depth0[:, :, 20:28] = 0.05
    poses = [item["pose"][:, 0].double().clone(), item["pose"][:, 1].double().clone()]
    poses[0][:, 0, 3] += 2.0
    motions0 = [item["motion"][:, 0].double(), item["motion"][:, 1].double()]
    item64 = {**{k: v.double() for k, v in item.items()}, "pose": torch.stack(poses, 1)}

    def run(fn):
        depth = depth0.clone().requires_grad_(True)
        motions = [m.clone().requires_grad_(True) for m in motions0]
        loss, mask = fn(depth, motions)
        loss.backward()
        return loss.detach(), mask, depth.grad, [m.grad for m in motions]

    def reference(depth, motions):
        return _two_pass_photometric(item64, depth, motions, use_automask)

    # the objective's loss carries the other terms too: compare the photometric term alone
    weights = LossWeights(motion_smoothness=0.0, depth_smoothness=0.0, sparsity=0.0)
    ours = functools.partial(_photometric_only, item64, weights, use_automask)
    valid = torch.cat(
        [warp(s, depth0, T, item64["K"], motion=m)[1] for s, T, m in
         zip(item64["image"][:, 1:].unbind(1), poses, motions0)], 1
    )  # fmt: skip
    seen_by = valid.sum(1)
    assert all(bool((seen_by == n).any()) for n in (0, 1, 2))  # every case occurs
    got, want = run(ours), run(reference)
    torch.testing.assert_close(got[0], want[0], rtol=1e-12, atol=0)
    assert torch.equal(got[1], want[1])
    torch.testing.assert_close(got[2], want[2], rtol=1e-10, atol=1e-14)
    for g, w in zip(got[3], want[3]):
        torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-14)


def _photometric_only(item, weights, use_automask, depth, motions):
    out = self_supervised_objective(
        **_args(item, depth), motions=motions, use_automask=use_automask, weights=weights
    )
    return out.loss, out.mask
