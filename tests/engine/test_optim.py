"""Tests of dyna_geom.engine.optim: the kernel choice and Adam's update."""

from __future__ import annotations

import pytest
import torch

from dyna_geom.engine.optim import adam, fused_supported, warmup_cosine


def test_fused_support_by_device() -> None:
    assert fused_supported("cuda")
    assert not fused_supported("meta")
    assert fused_supported("cpu") == (torch.torch_version.TorchVersion(torch.__version__) >= "2.4")


def test_adam_picks_fused_on_cpu_where_supported() -> None:
    opt = adam(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
    if fused_supported("cpu"):
        assert opt.defaults["fused"] and not opt.defaults["foreach"]
    else:
        assert opt.defaults["foreach"]


@pytest.mark.parametrize("weight_decay", [0.0, 1e-2])
def test_adam_matches_the_reference_update(weight_decay: float) -> None:
    """Ten steps of :func:`adam` and of the per-tensor ``torch.optim.Adam`` on the same
    gradients agree to float32 rounding."""
    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.Flatten(), torch.nn.Linear(16, 2))
    b = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.Flatten(), torch.nn.Linear(16, 2))
    b.load_state_dict(a.state_dict())
    ours = adam(a.parameters(), lr=1e-2, betas=(0.9, 0.99), weight_decay=weight_decay)
    ref = torch.optim.Adam(
        b.parameters(), lr=1e-2, betas=(0.9, 0.99), weight_decay=weight_decay, foreach=False
    )
    for _ in range(10):
        x = torch.randn(5, 3, 4, 4)
        for net, opt in ((a, ours), (b, ref)):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def _lrs(sched: torch.optim.lr_scheduler.LRScheduler, steps: int) -> list[float]:
    opt = sched.optimizer
    out = []
    for _ in range(steps):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def test_warmup_cosine_follows_its_formula() -> None:
    """Warm-up ``lr * (s + 1) / W``, then ``lr * (f + (1 - f) * (1 + cos(pi * t)) / 2)`` with
    ``t = (s - W) / (T - W)``, held at ``lr * f`` after ``T``."""
    import math

    lr, total, warm, final = 3e-3, 20, 4, 0.1
    opt = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=lr)
    got = _lrs(warmup_cosine(opt, total, warm, final), total + 5)
    for s, value in enumerate(got):
        if s < warm:
            want = lr * (s + 1) / warm
        else:
            t = min(1.0, (s - warm) / (total - warm))
            want = lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t)))
        assert value == pytest.approx(want, rel=1e-12), s
    assert max(got) == pytest.approx(lr) and got[-1] == pytest.approx(lr * final)


def test_warmup_cosine_resumes_from_its_state() -> None:
    """A schedule rebuilt and then loaded with the optimiser's and its own state dicts (the
    trainer's resume order) continues where the first one stopped."""
    opt = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=1.0)
    sched = warmup_cosine(opt, 12, 3)
    whole = _lrs(sched, 12)
    opt2 = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=1.0)
    first = warmup_cosine(opt2, 12, 3)
    head = _lrs(first, 5)
    opt3 = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=1.0)
    second = warmup_cosine(opt3, 12, 3)
    opt3.load_state_dict(opt2.state_dict())
    second.load_state_dict(first.state_dict())
    assert head + _lrs(second, 7) == pytest.approx(whole, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"total_steps": 5, "warmup_steps": 5}, "total_steps must exceed warmup_steps"),
        ({"total_steps": 5, "warmup_steps": -1}, "warmup_steps >= 0"),
        ({"total_steps": 5, "final_factor": 1.5}, r"final_factor must be in \[0, 1\], got 1.5"),
    ],
)
def test_warmup_cosine_refuses_bad_lengths(kwargs: dict, match: str) -> None:
    opt = torch.optim.SGD(torch.nn.Linear(2, 1).parameters(), lr=1.0)
    with pytest.raises(ValueError, match=match):
        warmup_cosine(opt, **kwargs)
