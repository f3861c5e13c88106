"""How well each depth gate finds the moving objects, on a trained model's validation frames.

For a checkpoint of either recipe, every gate route (``task.gate.kind``) is computed on the
model's own depth for the validation split and compared with the true ``dynamic_mask``: the
share of pixels gated, recall (moving pixels gated) and precision (gated pixels that move), and
the recall on the moving pixels that have already become holes (predicted, after per-image
median scaling, more than twice as far as they are). ``--by-kind`` also prints, per kind of
moving object of the synthetic scenes (oncoming, crossing, co-moving), its pixels and the share
of them that are holes. ``--hole-rows`` also prints where the
holes lie against the ground plane (:func:`~dyna_geom.losses.ground_plane_bound`): per band
of rows below the principal point, their count and the quartiles of depth / bound (1: on the
road; the ground-plane gate holds back those above ``1 + ground_margin``); ``--height mode``
takes the camera height most pixels below the horizon share instead of the bottom rows'.

    python benchmarks/gate_quality.py --checkpoint runs/study/mono_truepose_long_s0 \\
        [--recipe monodepth2] [--kinds outliers,order,outliers+order] [--items 16] \\
        [--hole-rows [--height mode]]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, get_args

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # helpers.load_recipe: the recipes are scripts

from helpers import load_recipe  # noqa: E402

from dyna_geom.data.synthetic import KIND_NAMES, SyntheticScenes  # noqa: E402
from dyna_geom.losses import ground_plane_bound  # noqa: E402
from dyna_geom.losses.gates import GroundHeight  # noqa: E402
from dyna_geom.selfsup.builders import build_dataset  # noqa: E402
from dyna_geom.selfsup.loader import load_task  # noqa: E402

KEYS = ("image", "K", "depth", "pose", "dynamic_mask", "instance")
#: the keys a run with the pose from geometry also needs (``data.pose_height``)
TWO_VIEW_KEYS = ("two_view_pose", "two_view_usable", "camera_height", "beyond_road")


def validation_batches(cfg: Any, items: int, batch_size: int = 8) -> list[dict[str, torch.Tensor]]:
    """The first ``items`` validation clips of ``cfg.data``, with their truth (:data:`KEYS`),
    in batches of ``batch_size``; more clips than the split holds is an error."""
    ds = build_dataset(cfg.data, "val")
    available = len(ds)  # type: ignore[arg-type]
    if not 1 <= items <= available:
        raise ValueError(f"--items must be in 1..{available} (the validation clips), got {items}")
    out = []
    for start in range(0, items, batch_size):
        its = [ds[i] for i in range(start, min(start + batch_size, items))]
        keys = [k for k in (*KEYS, *TWO_VIEW_KEYS) if k in its[0]]
        out.append({k: torch.stack([torch.as_tensor(it[k]) for it in its]) for k in keys})
    return out


def _holes(depth: torch.Tensor, gt: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
    """Moving pixels predicted (median-scaled per image) more than twice as far as they are."""
    valid = gt > 0
    scaled = torch.empty_like(depth)
    for b in range(depth.shape[0]):
        ratio = gt[b][valid[b]].median() / depth[b][valid[b]].median()
        scaled[b] = depth[b] * ratio
    return moving & valid & (scaled > 2 * gt)


def gate_quality(
    recipe: str, checkpoint: str, kinds: list[str], items: int, overrides: Sequence[str] = ()
) -> dict[str, Any]:
    """The figures of every route in ``kinds`` on ``items`` validation frames, the gate's
    settings changed by ``overrides`` (``task.gate.road_margin=0.02``, ...)."""
    spec = load_recipe(recipe).SPEC
    rows: dict[str, Any] = {}
    for kind in kinds:
        task, cfg = load_task(
            spec, checkpoint, [f"task.gate.kind={kind}", "task.gate.start_step=0", *overrides]
        )
        sums = dict.fromkeys(("pixels", "moving", "gated", "both", "holes", "holes_gated"), 0.0)
        with torch.no_grad():
            for batch in validation_batches(cfg, items):
                _, extra = task.compute(batch)
                gated = extra["gate"] < 0.5
                moving = batch["dynamic_mask"] > 0.5
                holes = _holes(extra["depth"], batch["depth"], moving)
                for key, value in (
                    ("pixels", gated.numel()),
                    ("moving", moving.sum()),
                    ("gated", gated.sum()),
                    ("both", (gated & moving).sum()),
                    ("holes", holes.sum()),
                    ("holes_gated", (holes & gated).sum()),
                ):
                    sums[key] += float(value)
        rows[kind] = {
            "step": task.step,
            "gated": sums["gated"] / sums["pixels"],
            "moving": sums["moving"] / sums["pixels"],
            "recall": sums["both"] / max(sums["moving"], 1.0),
            "precision": sums["both"] / max(sums["gated"], 1.0),
            "hole_share_of_moving": sums["holes"] / max(sums["moving"], 1.0),
            "hole_recall": sums["holes_gated"] / max(sums["holes"], 1.0),
        }
    return rows


def predicted_holes(
    recipe: str, checkpoint: str, items: int
) -> tuple[Any, list[tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]]]:
    """The checkpoint's config and, per batch of the first ``items`` validation clips,
    ``(batch, the model's depth, its holes)`` (:func:`_holes`)."""
    task, cfg = load_task(load_recipe(recipe).SPEC, checkpoint)
    out = []
    with torch.no_grad():
        for batch in validation_batches(cfg, items):
            depth = task.compute(batch)[1]["depth"]
            out.append((batch, depth, _holes(depth, batch["depth"], batch["dynamic_mask"] > 0.5)))
    return cfg, out


#: the bands of rows below the principal point that ``--hole-rows`` reports
BANDS = ((-math.inf, 0), (0, 6), (6, 12), (12, 20), (20, math.inf))


def holes_against_the_ground(
    recipe: str, checkpoint: str, items: int, height: GroundHeight = "bottom"
) -> list[dict[str, Any]]:
    """Per band of :data:`BANDS`: the holes there and the quartiles of their depth over the
    ground plane's (:func:`~dyna_geom.losses.ground_plane_bound` of the model's depth, the
    camera height found by ``height``)."""
    ratios, rows = [], []
    for batch, depth, holes in predicted_holes(recipe, checkpoint, items)[1]:
        bound, below = ground_plane_bound(depth, batch["K"], height=height)
        ratios.append((depth / bound)[holes])
        rows.append(below.expand_as(depth)[holes])
    ratio, row = torch.cat(ratios), torch.cat(rows)
    out = []
    for lo, hi in BANDS:
        sel = ratio[(row >= lo) & (row < hi)]
        q = sel.quantile(torch.tensor([0.25, 0.5, 0.75])).tolist() if sel.numel() else []
        out.append({"rows": (lo, hi), "holes": int(sel.numel()), "quartiles": q})
    return out


def holes_by_kind(recipe: str, checkpoint: str, items: int) -> dict[str, dict[str, float]]:
    """Per kind of moving object (:data:`~dyna_geom.data.synthetic.KIND_NAMES`): its pixels on
    the first ``items`` validation clips and the share of them that are holes."""
    cfg, predicted = predicted_holes(recipe, checkpoint, items)
    ds = build_dataset(cfg.data, "val")  # the scenes' object kinds (nothing is rendered)
    if not isinstance(ds, SyntheticScenes):
        raise ValueError(
            f"--by-kind needs the synthetic scenes, got data.dataset={cfg.data.dataset!r}"
        )
    counts: dict[str, list[int]] = {}
    first = 0
    for batch, _, holes in predicted:
        moving = batch["dynamic_mask"] > 0.5
        for b in range(moving.shape[0]):
            for box, kind in enumerate(ds.scene(first + b).kind):
                pixels = (batch["instance"][b] == box + 1) & moving[b]
                c = counts.setdefault(KIND_NAMES[int(kind)], [0, 0])
                c[0] += int(pixels.sum())
                c[1] += int((pixels & holes[b]).sum())
        first += moving.shape[0]
    return {k: {"pixels": n, "hole_share": h / n} for k, (n, h) in sorted(counts.items()) if n > 0}


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="a run folder or a checkpoint file")
    p.add_argument("--recipe", default="monodepth2", choices=["monodepth2", "dyna_depthformer"])
    p.add_argument("--kinds", default="outliers,order,outliers+order")
    p.add_argument("--items", type=int, default=16, help="validation clips (the cpu preset's 16)")
    p.add_argument("--set", nargs="*", default=[], help="gate settings: task.gate.KEY=VALUE")
    p.add_argument("--by-kind", action="store_true", help="the holes per kind of moving object")
    p.add_argument(
        "--hole-rows", action="store_true", help="where the holes lie against the ground"
    )
    p.add_argument(
        "--height", default="bottom", choices=get_args(GroundHeight), help="the --hole-rows plane's"
    )
    a = p.parse_args()
    if a.hole_rows:
        print("| rows below cy | holes | depth / ground bound: 25 % / 50 % / 75 % |")
        print("|---|---|---|")
        for band in holes_against_the_ground(a.recipe, a.checkpoint, a.items, a.height):
            q = " / ".join(f"{v:.2f}" for v in band["quartiles"])
            lo, hi = band["rows"]
            where = (
                "above"
                if lo == -math.inf
                else f">= {lo}"
                if hi == math.inf
                else f"{lo} .. {hi - 1}"
            )
            print(f"| {where} | {band['holes']} | {q} |")
    if a.by_kind:
        print("| moving objects | pixels | holes / pixels |")
        print("|---|---|---|")
        for kind, r in holes_by_kind(a.recipe, a.checkpoint, a.items).items():
            print(f"| {kind} | {r['pixels']} | {r['hole_share']:.3f} |")
    rows = gate_quality(a.recipe, a.checkpoint, a.kinds.split(","), a.items, a.set)
    print("| route | step | gated | moving | recall | precision | holes / moving | hole recall |")
    print("|---|---|---|---|---|---|---|---|")
    for kind, r in rows.items():
        print(
            f"| {kind} | {r['step']} | {r['gated']:.3f} | {r['moving']:.3f} | {r['recall']:.3f} "
            f"| {r['precision']:.3f} | {r['hole_share_of_moving']:.3f} | {r['hole_recall']:.3f} |"
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
