"""Per-pixel minimum reprojection over sources, auto-masking and warp-validity masking.

Convention (for every function here):
    - Errors are ``(B, S, H, W)`` float tensors, one channel per source frame ``s`` (e.g.
      ``torch.cat([photometric_error(warped_s, target) for s in sources], 1)``), all >= 0.
    - ``identity`` holds the errors of the *un-warped* sources against the target
      (``photometric_error(source_s, target)``); ``valid`` is the warps' validity, ``(B, S, H, W)``
      bool (``torch.cat`` of each warp's ``(B, 1, H, W)`` mask).
    - Masks are ``(B, 1, H, W)`` bool; the loss map is 0 (finite, no gradient) where the mask is
      False, so both ``loss.mean()`` and :func:`masked_mean` are safe.
"""

from __future__ import annotations

import torch
from torch import nn

from dyna_geom._checks import check_tensor

__all__ = ["min_reprojection", "automask", "masked_mean", "MinReprojection"]


def _check_errors(
    reprojection: torch.Tensor, identity: torch.Tensor | None, valid: torch.Tensor | None
) -> None:
    check_tensor(reprojection, "reprojection")
    if reprojection.dim() != 4 or reprojection.shape[1] < 1:
        raise ValueError(
            f"reprojection must have shape (B, S, H, W) with S >= 1, got {tuple(reprojection.shape)}"
        )
    if identity is not None:
        check_tensor(identity, "identity")
        if identity.shape != reprojection.shape:
            raise ValueError(
                f"identity must have the shape of reprojection {tuple(reprojection.shape)}, "
                f"got {tuple(identity.shape)}"
            )
    if valid is not None:
        if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool:
            got = valid.dtype if isinstance(valid, torch.Tensor) else type(valid).__name__
            raise ValueError(f"valid must be a bool tensor, got {got}")
        if valid.shape != reprojection.shape:
            raise ValueError(
                f"valid must have the shape of reprojection {tuple(reprojection.shape)}, "
                f"got {tuple(valid.shape)}"
            )


class _SourceMin(torch.autograd.Function):
    """``x (B, S, H, W) -> min over S (B, 1, H, W)`` with the gradient of ``torch.min(x, 1)``.

    The value is ``amin`` (a vectorised reduction; ``torch.min`` with indices over dim 1 of an
    NCHW tensor is some 40x slower on a CPU); the gradient goes to the first source that
    attains the minimum, as ``torch.min``'s indices (the first minimal value) route it. The
    errors it sees are finite (NaN would take no gradient here).
    """

    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        best = x.amin(dim=1, keepdim=True)
        winner = x == best
        if x.shape[1] > 1:  # ties: only the first minimal source wins
            winner &= winner.cumsum(1) == 1
        ctx.save_for_backward(winner)
        return best

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # type: ignore[override]
        (winner,) = ctx.saved_tensors
        return torch.where(winner, grad, torch.zeros((), dtype=grad.dtype, device=grad.device))


def _min_valid(
    reprojection: torch.Tensor, valid: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(min over valid sources (B,1,H,W), any source valid (B,1,H,W)); invalid never wins."""
    if valid is None:
        best = _SourceMin.apply(reprojection)
        return best, torch.ones_like(best, dtype=torch.bool)
    big = torch.finfo(reprojection.dtype).max
    best = _SourceMin.apply(torch.where(valid, reprojection, big))
    return best, valid.any(dim=1, keepdim=True)


#: Deterministic tie-break of the auto-mask: a pixel counts where the best reprojection error is
#: below the lowest identity error plus this margin (monodepth2 adds ``1e-5 * randn`` instead).
AUTOMASK_TIE_BREAK = 1e-5


def _automask_from(
    best: torch.Tensor, any_valid: torch.Tensor, identity: torch.Tensor
) -> torch.Tensor:
    # ties (and near-ties) count, see min_reprojection
    return any_valid & (best < identity.amin(dim=1, keepdim=True) + AUTOMASK_TIE_BREAK)


def min_reprojection(
    reprojection: torch.Tensor,
    identity: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Per-pixel minimum reprojection error over sources, with auto-masking and validity.

    .. math::

        \ell(p) = \min_{s:\,\mathrm{valid}_s(p)} pe_s(p), \qquad
        \mu(p) = \big[\exists s: \mathrm{valid}_s(p)\big] \cdot
                 \big[\min_{s\,\mathrm{valid}} pe_s(p) < \min_s pe^{id}_s(p)\big]

    (monodepth2's minimum reprojection and auto-mask, plus the warps' validity).

    Convention:
        - ``valid``: a source whose warp is invalid at ``p`` (behind the camera, outside the
          image) can never win the minimum there; a pixel valid in no source leaves the loss
          (mask False).
        - ``identity`` (auto-masking): a pixel counts only where the best reprojection error is
          lower than every identity error plus :data:`AUTOMASK_TIE_BREAK` (1e-5), a
          deterministic version of monodepth2's ``identity + 1e-5 * randn`` (no unseeded
          noise). Exact ties *count*: a warp that equals the identity (e.g. infinite depth
          under forward motion) keeps its loss and gradient. A source unchanged from the
          target (static camera) has identity error 0 and is masked wherever the warp is off
          by more than the margin. The identity errors are not restricted by ``valid`` (an
          un-warped source has no validity). Why both rules: ``docs/parity.md``, "Losses".
        - Returns ``loss`` equal to the minimum where ``mask`` and exactly 0 elsewhere (finite
          everywhere, zero gradient outside the mask). ``loss.mean()`` reproduces monodepth2's
          reduction up to the identity errors it averages in (which carry no gradient);
          :func:`masked_mean` averages over the counted pixels only.
        - Gradient of the minimum goes to the winning source (``torch.min`` semantics).

    Args:
        reprojection: errors of the warped sources.
        identity: errors of the un-warped sources (enables auto-masking).
        valid: the warps' validity masks.

    Returns:
        ``(loss, mask)``.

    Shape:
        - reprojection, identity, valid: :math:`(B, S, H, W)`
        - loss: :math:`(B, 1, H, W)`; mask: :math:`(B, 1, H, W)` bool

    Example:
        >>> reproj = torch.tensor([0.2, 0.5]).view(1, 2, 1, 1)
        >>> identity = torch.tensor([0.1, 0.9]).view(1, 2, 1, 1)
        >>> min_reprojection(reproj)[0].flatten()
        tensor([0.2000])
        >>> loss, mask = min_reprojection(reproj, identity)  # identity 0.1 beats 0.2
        >>> loss.flatten(), mask.flatten()
        (tensor([0.]), tensor([False]))
        >>> valid = torch.tensor([False, True]).view(1, 2, 1, 1)
        >>> min_reprojection(reproj, valid=valid)[0].flatten()
        tensor([0.5000])
    """
    _check_errors(reprojection, identity, valid)
    best, mask = _min_valid(reprojection, valid)
    if identity is not None:
        mask = _automask_from(best, mask, identity)
    loss = torch.where(mask, best, torch.zeros((), dtype=best.dtype, device=best.device))
    return loss, mask


def automask(
    reprojection: torch.Tensor, identity: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """The auto-mask of :func:`min_reprojection` alone (True = the pixel counts).

    Args:
        reprojection: errors of the warped sources.
        identity: errors of the un-warped sources.
        valid: the warps' validity masks.

    Returns:
        the mask; False where an identity error is at most the best valid reprojection error
        or where no source is valid.

    Shape:
        - reprojection, identity, valid: :math:`(B, S, H, W)`
        - output: :math:`(B, 1, H, W)` bool

    Example:
        >>> reproj = torch.full((1, 2, 2, 2), 0.3)
        >>> identity = torch.tensor([[0.0, 0.5], [0.5, 0.5]]).view(1, 1, 2, 2).expand(1, 2, 2, 2)
        >>> automask(reproj, identity)[0, 0]
        tensor([[False,  True],
                [ True,  True]])
    """
    if identity is None:
        raise ValueError("identity must be a tensor of identity errors, got None")
    _check_errors(reprojection, identity, valid)
    best, any_valid = _min_valid(reprojection, valid)
    return _automask_from(best, any_valid, identity)


def masked_mean(loss: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``loss`` over the pixels where ``mask`` is True; 0 (not NaN) for an empty mask.

    Args:
        loss: per-pixel values, e.g. the first output of :func:`min_reprojection`.
        mask: bool mask broadcastable to ``loss`` (``None``: plain mean).

    Returns:
        a scalar; its gradient is ``mask / count`` (zero for an empty mask).

    Example:
        >>> loss = torch.tensor([1.0, 3.0, 100.0])
        >>> masked_mean(loss, torch.tensor([True, True, False]))
        tensor(2.)
        >>> masked_mean(loss, torch.zeros(3, dtype=torch.bool))
        tensor(0.)
    """
    check_tensor(loss, "loss")
    if mask is None:
        return loss.mean()
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise ValueError("mask must be a bool tensor")
    try:
        mask_b = mask.expand_as(loss)
    except RuntimeError as e:
        raise ValueError(
            f"mask {tuple(mask.shape)} must broadcast to loss {tuple(loss.shape)}"
        ) from e
    zero = torch.zeros((), dtype=loss.dtype, device=loss.device)
    total = torch.where(mask_b, loss, zero).sum()
    count = mask_b.sum().clamp(min=1).to(loss.dtype)
    return total / count


class MinReprojection(nn.Module):
    """Module form of :func:`min_reprojection`; ``forward`` returns ``(loss, mask)``.

    Args:
        use_automask: pass ``identity`` on to the function (auto-masking) when given.

    Example:
        >>> loss, mask = MinReprojection()(torch.rand(2, 2, 4, 5), torch.rand(2, 2, 4, 5))
        >>> loss.shape, mask.dtype
        (torch.Size([2, 1, 4, 5]), torch.bool)
    """

    def __init__(self, use_automask: bool = True) -> None:
        super().__init__()
        self.use_automask = bool(use_automask)

    def forward(
        self,
        reprojection: torch.Tensor,
        identity: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return min_reprojection(reprojection, identity if self.use_automask else None, valid)

    def extra_repr(self) -> str:
        return f"use_automask={self.use_automask}, tie_break={AUTOMASK_TIE_BREAK}"
