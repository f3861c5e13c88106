"""Small constructors shared by the tests (cameras, poses, smooth depth maps)."""

from __future__ import annotations

import importlib.util
import math
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch

from dyna_geom.geometry import pose_from_axis_angle


def make_K(
    B: int,
    H: int,
    W: int,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> torch.Tensor:
    """Per-sample KITTI-like pixel intrinsics with a little jitter (asymmetric fx != fy)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0] = 0.58 * W * (1 + 0.1 * torch.rand(B, generator=g, dtype=dtype))
    K[:, 1, 1] = 1.92 * H * (1 + 0.1 * torch.rand(B, generator=g, dtype=dtype))
    K[:, 0, 2] = (W - 1) / 2 + torch.randn(B, generator=g, dtype=dtype)
    K[:, 1, 2] = (H - 1) / 2 + torch.randn(B, generator=g, dtype=dtype)
    K[:, 2, 2] = 1.0
    return K.to(device)


def make_pose(
    B: int,
    dtype: torch.dtype = torch.float64,
    scale_r: float = 0.02,
    scale_t: float = 0.3,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """Small generic ego-motions (off the identity, off the pixel lattice)."""
    g = torch.Generator().manual_seed(seed)
    aa = scale_r * torch.randn(B, 3, generator=g, dtype=dtype)
    t = scale_t * torch.randn(B, 3, generator=g, dtype=dtype)
    return pose_from_axis_angle(aa, t).to(device)


def make_depth(
    B: int,
    H: int,
    W: int,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
    lo: float = 2.0,
    hi: float = 30.0,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """A smooth positive depth map (low-frequency sinusoids) in [lo, hi]."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(
        torch.linspace(0, 1, H, dtype=dtype), torch.linspace(0, 1, W, dtype=dtype), indexing="ij"
    )
    out = []
    for _ in range(B):
        a, b, c = (torch.rand(3, generator=g, dtype=dtype) * 2 * math.pi).tolist()
        f = 0.5 + 0.25 * torch.sin(3 * u + a) + 0.25 * torch.cos(2 * v + b + c * u)
        out.append(lo + (hi - lo) * f)
    return torch.stack(out).unsqueeze(1).to(device)


def make_image(
    B: int,
    C: int,
    H: int,
    W: int,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """A smooth random image in [0, 1] (bilinear sampling of it is well conditioned)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(B, C, max(2, H // 4), max(2, W // 4), generator=g, dtype=dtype)
    return torch.nn.functional.interpolate(
        coarse, size=(H, W), mode="bilinear", align_corners=False
    ).to(device)


def load_script(relative: str) -> ModuleType:
    """The repository's script at ``relative`` (e.g. ``"benchmarks/motion_rung.py"``) as a
    module, loaded once per test session."""
    module_name = "_test_script_" + relative.replace("/", "_").removesuffix(".py")
    if module_name not in sys.modules:
        path = Path(__file__).resolve().parents[1] / relative
        spec = importlib.util.spec_from_file_location(module_name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[module_name] = module
        spec.loader.exec_module(module)
    return sys.modules[module_name]


def load_recipe(name: str) -> ModuleType:
    """The recipe script ``recipes/<name>.py`` as a module (loaded once per test session)."""
    return load_script(f"recipes/{name}.py")


def saved_tensor_bytes(forward: Callable[[], torch.Tensor]) -> int:
    """Bytes of the tensors autograd saves for the backward while ``forward()`` runs; the scalar
    it returns is then backpropagated (so checkpointed recomputation is exercised too)."""
    total = 0

    def pack(t: torch.Tensor) -> torch.Tensor:
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = forward()
    out.backward()
    return total
