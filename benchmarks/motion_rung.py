"""The motion rung of the learning ladder: MotionNet's residual field trained alone, on the true
depth and the true pose, then compared with the true object motion (docs/studies/motion-field.md,
"Rung 1").

The depth and the ego-motion come from the synthetic scenes' ground truth, so the only thing
learned is the motion field ``T_res``; the objective is the paper's (min-reprojection
photometric term with auto-mask and validity, motion smoothness, group sparsity) through
:func:`dyna_geom.objective.self_supervised_objective`. The budget is the main job's: 1500 steps
of batch 4 at 64x224 over the 1000 cached training clips, frames (0, -1, 1), Adam 5e-4 with the
``cpu`` preset's drop (x0.1 for the sixth epoch) and clipping at norm 10; the network is the
``cpu`` preset's MotionNet (ResNet-18 at width 32). Each route is a set of overrides:

    python benchmarks/motion_rung.py --route paper           # one route (results.json per route)
    python benchmarks/motion_rung.py --route paper,scale1    # several, one after the other
    python benchmarks/motion_rung.py --table                 # the markdown table of all finished

Outputs go to ``runs/motion_rung/<route>/results.json``; a route whose file exists is not rerun.
The rendered splits are cached once in ``runs/motion_rung/data_*.pt``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from dyna_geom.data import SyntheticScenes
from dyna_geom.geometry import backproject, transform_points
from dyna_geom.losses import photometric_error
from dyna_geom.metrics.motion import MotionFieldEvaluator
from dyna_geom.nn import MotionNet
from dyna_geom.objective import LossWeights, self_supervised_objective
from dyna_geom.warping import reproject, warp

ROOT = Path(__file__).resolve().parents[1]
SKY_DEPTH = 100.0  # the depth given to sky pixels (no ground truth): the decoder's max depth


@dataclass(frozen=True)
class RungConfig:
    """One route of the rung: the main job's budget plus the settings a route may change."""

    steps: int = 1500
    batch_size: int = 4
    lr: float = 5e-4
    lr_drop_step: int = 1250  # the cpu preset's drop at epoch 5 of 250 steps
    grad_clip: float = 10.0
    seed: int = 0
    width: int = 32
    motion_scale: float = 0.01
    field_scaling: str = "metric"
    pyramid_levels: int = 0
    field_stride: int = 1
    refine_iterations: int = 1
    automask: bool = True
    sparsity: float = 0.01
    motion_smoothness: float = 0.01
    description: str = "the paper's objective and the cpu preset's MotionNet"


#: the rung-1 field: relative to the depth, head scale 0.1, photometric on 3 coarser levels
_FIELD = RungConfig(field_scaling="depth", motion_scale=0.1, pyramid_levels=3)
_FIELD_TEXT = "field relative to the depth, head scale 0.1, 3 coarser levels"

ROUTES: dict[str, RungConfig] = {
    "paper": RungConfig(),
    "no_automask": RungConfig(automask=False, description="auto-mask off"),
    "depth_s0.1_pyr3": replace(
        _FIELD,
        description="field relative to the depth, head scale 0.1, photometric on 3 coarser levels",
    ),
    "depth_s0.1_pyr3_noam": replace(_FIELD, automask=False, description="the same, auto-mask off"),
    "depth_s0.1_pyr3_noam_stride8": replace(
        _FIELD,
        automask=False,
        field_stride=8,
        description=f"{_FIELD_TEXT}, auto-mask off, one translation per 8x8 cell",
    ),
    "depth_s0.1_pyr3_noam_nosparsity": replace(
        _FIELD,
        automask=False,
        sparsity=0.0,
        description=f"{_FIELD_TEXT}, auto-mask off, no sparsity",
    ),
    "depth_s0.1_pyr3_sparsity0.1": replace(
        _FIELD, sparsity=0.1, description=f"{_FIELD_TEXT}, sparsity weight 0.1"
    ),
}


def load_split(split: str, length: int, cache_dir: Path) -> dict[str, torch.Tensor]:
    """The split's items stacked (images as uint8), rendered once and cached on disk."""
    path = cache_dir / f"data_{split}_{length}.pt"
    if path.is_file():
        return torch.load(path)
    ds = SyntheticScenes(split, height=64, width=224, frame_ids=(0, -1, 1), length=length)
    items = [ds[i] for i in range(length)]
    keys = ("depth", "pose", "motion", "dynamic_mask", "K")
    data = {k: torch.stack([it[k] for it in items]) for k in keys}
    data["image"] = torch.stack([(it["image"] * 255).round().to(torch.uint8) for it in items])
    cache_dir.mkdir(parents=True, exist_ok=True)
    torch.save(data, path)
    return data


def batch_of(data: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """Items ``idx`` as float tensors; sky (depth 0) gets :data:`SKY_DEPTH` for warping."""
    out = {k: v[idx] for k, v in data.items()}
    out["image"] = out["image"].float() / 255.0
    out["has_depth"] = out["depth"] > 0
    out["depth"] = torch.where(
        out["has_depth"], out["depth"], torch.full_like(out["depth"], SKY_DEPTH)
    )
    return out


def fields(net: MotionNet, b: dict[str, torch.Tensor], iterations: int) -> list[torch.Tensor]:
    """The refined field of each source on the true depth and pose."""
    image = b["image"]
    return [
        net.refine(image[:, 0], image[:, s], b["depth"], b["pose"][:, s - 1], b["K"], iterations)[0]
        for s in range(1, image.shape[1])
    ]


def build_net(cfg: RungConfig) -> MotionNet:
    """The route's MotionNet (ResNet-18 pair encoder at ``cfg.width``)."""
    return MotionNet(
        18,
        width=cfg.width,
        motion_scale=cfg.motion_scale,
        field_scaling=cfg.field_scaling,
        field_stride=cfg.field_stride,
    )


def train(cfg: RungConfig, data: dict[str, torch.Tensor], log: Path) -> MotionNet:
    """Train MotionNet's field (the pose head is unused) for ``cfg.steps`` steps."""
    torch.manual_seed(cfg.seed)
    net = build_net(cfg)
    params = [*net.encoder.parameters(), *net.motion_head.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    weights = LossWeights(sparsity=cfg.sparsity, motion_smoothness=cfg.motion_smoothness)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = data["image"].shape[0]
    order = torch.randperm(n, generator=gen)
    rows = ["step,loss,photometric,motion_smoothness,sparsity,counted,seconds"]
    t0 = time.perf_counter()
    net.train()
    for step in range(cfg.steps):
        start = (step * cfg.batch_size) % n
        if start + cfg.batch_size > n:
            order, start = torch.randperm(n, generator=gen), 0
        if step == cfg.lr_drop_step:
            for g in opt.param_groups:
                g["lr"] = cfg.lr * 0.1
        b = batch_of(data, order[start : start + cfg.batch_size])
        image = b["image"]
        motions = fields(net, b, cfg.refine_iterations)
        out = self_supervised_objective(
            image[:, 0],
            [image[:, s] for s in range(1, image.shape[1])],
            [b["depth"]],
            [1.0 / b["depth"]],
            [b["pose"][:, s] for s in range(image.shape[1] - 1)],
            b["K"],
            motions,
            weights=weights,
            use_automask=cfg.automask,
            pyramid_levels=cfg.pyramid_levels,
        )
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            t = out.terms
            rows.append(
                f"{step},{out.loss.item():.5f},{t['photometric'].item():.5f},"
                f"{t['motion_smoothness'].item():.6f},{t['sparsity'].item():.6f},"
                f"{t['counted'].item():.4f},{time.perf_counter() - t0:.1f}"
            )
            log.write_text("\n".join(rows) + "\n")
    return net


def _pixel_grid(uv: torch.Tensor) -> torch.Tensor:
    """``(1, 2, H, W)`` the pixel coordinates ``(u, v)`` of ``uv``'s lattice."""
    h, w = uv.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack([u, v]).to(uv).unsqueeze(0)


def min_norm_field(b: dict[str, torch.Tensor], s: int) -> torch.Tensor:
    """The smallest field that sends every pixel exactly where the true field does: the true
    ``T_res`` less its component along the ray of the true source point (that component moves
    the point along its own ray, so the photometric loss cannot see it)."""
    points = transform_points(b["pose"][:, s], backproject(b["depth"], b["K"])) + b["motion"][:, s]
    ray = points / points.norm(dim=1, keepdim=True).clamp(min=1e-9)
    gt = b["motion"][:, s]
    return gt - (gt * ray).sum(1, keepdim=True) * ray


ORACLES = {
    "oracle_zero": ("no field (the rigid warp)", lambda b, s: torch.zeros_like(b["motion"][:, s])),
    "oracle_true": ("the true field (the photometric floor)", lambda b, s: b["motion"][:, s]),
    "oracle_min_norm": ("the smallest photometrically exact field (oracle)", min_norm_field),
}


@torch.no_grad()
def evaluate(
    net: MotionNet | None, data: dict[str, torch.Tensor], cfg: RungConfig, oracle: str | None = None
) -> dict[str, Any]:
    """The rung's figures on the test split (both sources of every item); ``moving`` pixels
    are split into those that move by under 1 px in the image (``image_static``: co-moving
    cars, the auto-mask's case) and the rest. ``image_epe``: the distance in pixels between
    where the predicted and the true field send a moving pixel in the source (the part of
    the field the photometric loss can see)."""
    if net is not None:
        net.eval()
    evs = {k: MotionFieldEvaluator() for k in ("all", "image_static", "image_moving")}
    photo: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("moving_field", "moving_rigid", "static_field", "static_rigid")
    }
    image_epe: list[torch.Tensor] = []
    n = data["image"].shape[0]
    for start in range(0, n, 8):
        b = batch_of(data, torch.arange(start, min(start + 8, n)))
        image = b["image"]
        if net is None:
            motions = [ORACLES[str(oracle)][1](b, s) for s in range(image.shape[1] - 1)]
        else:
            motions = fields(net, b, cfg.refine_iterations)
        for s, motion in enumerate(motions):
            T, gt = b["pose"][:, s], b["motion"][:, s]
            _, valid_true = warp(image[:, s + 1], b["depth"], T, b["K"], motion=gt)
            moving = (b["dynamic_mask"] > 0) & b["has_depth"] & valid_true
            static = (b["dynamic_mask"] == 0) & b["has_depth"]
            uv_true, _ = reproject(b["depth"], T, b["K"], motion=gt)
            slow = (uv_true - _pixel_grid(uv_true)).norm(dim=1, keepdim=True) < 1.0
            evs["all"].update(motion, gt, moving, static)
            uv_pred, _ = reproject(b["depth"], T, b["K"], motion=motion)
            image_epe.append((uv_pred - uv_true).norm(dim=1, keepdim=True)[moving])
            evs["image_static"].update(motion, gt, moving & slow, static)
            evs["image_moving"].update(motion, gt, moving & ~slow, static)
            for name, m in (("field", motion), ("rigid", None)):
                warped, _ = warp(image[:, s + 1], b["depth"], T, b["K"], motion=m)
                err = photometric_error(warped, image[:, 0])
                photo[f"moving_{name}"].append(err[moving])
                photo[f"static_{name}"].append(err[static])
    out: dict[str, Any] = evs["all"].metrics()
    for k in ("image_static", "image_moving"):
        m = evs[k].metrics()
        for key in ("moving_rel_epe_median", "moving_within_30", "moving_pixels"):
            out[f"{k}_{key}"] = m[key]
    for k, v in photo.items():
        out[f"photometric_{k}"] = float(torch.cat(v).mean())
    epe = torch.cat(image_epe)
    out["image_epe_median"] = float(epe.median())
    out["image_within_1px"] = float((epe < 1.0).double().mean())
    return out


def run_route(
    name: str,
    out_dir: Path,
    train_data: dict[str, torch.Tensor],
    test_data: dict[str, torch.Tensor],
) -> dict[str, Any]:
    cfg = ROUTES[name]
    run = out_dir / name
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    net = train(cfg, train_data, run / "train.csv")
    seconds = time.perf_counter() - t0
    torch.save({"state_dict": net.state_dict(), "train_seconds": seconds}, run / "motion_net.pt")
    res = {
        "route": name,
        "config": asdict(cfg),
        "train_seconds": seconds,
        "test": evaluate(net, test_data, cfg),
    }
    (run / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def reevaluate(name: str, out_dir: Path, test_data: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Evaluate a route's saved network again (after the evaluation changed)."""
    if name in ORACLES:
        res = {
            "route": name,
            "config": {"description": ORACLES[name][0]},
            "train_seconds": 0.0,
            "test": evaluate(None, test_data, RungConfig(), oracle=name),
        }
        (out_dir / name).mkdir(parents=True, exist_ok=True)
        (out_dir / name / "results.json").write_text(json.dumps(res, indent=2) + "\n")
        return res["test"]
    cfg = ROUTES[name]
    saved = torch.load(out_dir / name / "motion_net.pt")
    net = build_net(cfg)
    net.load_state_dict(saved["state_dict"])
    res = {
        "route": name,
        "config": asdict(cfg),
        "train_seconds": saved["train_seconds"],
        "test": evaluate(net, test_data, cfg),
    }
    (out_dir / name / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    return res["test"]


def table(out_dir: Path) -> str:
    """The markdown table of every finished route."""
    lines = [
        "| route | moving: median rel. EPE (3D) | moving: within 30 % | moving: image EPE (px) "
        "/ within 1 px | static: median / p95 (m) | photometric moving: field / rigid "
        "| photometric static: field / rigid | minutes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in [*ROUTES, *ORACLES]:
        path = out_dir / name / "results.json"
        if not path.is_file():
            continue
        r = json.loads(path.read_text())
        m = r["test"]
        image = (
            f"{m['image_epe_median']:.2f} / {m['image_within_1px']:.2f}"
            if "image_epe_median" in m
            else "-"
        )
        lines.append(
            f"| {r['config']['description']} (`{name}`) | {m['moving_rel_epe_median']:.3f} | "
            f"{m['moving_within_30']:.3f} | {image} | "
            f"{m['static_median']:.3f} / {m['static_p95']:.3f} | "
            f"{m['photometric_moving_field']:.4f} / {m['photometric_moving_rigid']:.4f} | "
            f"{m['photometric_static_field']:.4f} / {m['photometric_static_rigid']:.4f} | "
            f"{r['train_seconds'] / 60:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--route", default="paper", help="comma-separated route names")
    p.add_argument("--runs-dir", default=str(ROOT / "runs" / "motion_rung"))
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--table", action="store_true", help="print the table of finished routes")
    p.add_argument("--evaluate", action="store_true", help="re-evaluate saved routes' networks")
    a = p.parse_args()
    out_dir = Path(a.runs_dir)
    if a.table:
        print(table(out_dir))
        return
    if a.threads:
        torch.set_num_threads(a.threads)
    train_data = load_split("train", 1000, out_dir)
    test_data = load_split("test", 200, out_dir)
    for name in a.route.split(","):
        if a.evaluate:
            print(name, json.dumps(reevaluate(name, out_dir, test_data)), flush=True)
            continue
        if (out_dir / name / "results.json").is_file():
            continue
        res = run_route(name, out_dir, train_data, test_data)
        print(name, json.dumps(res["test"]), f"{res['train_seconds'] / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
