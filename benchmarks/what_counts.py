"""Which pixels the auto-mask drops, and whether they could teach the depth.

For a checkpoint of either recipe, on the validation frames, the finest scale's minimum
reprojection is computed three ways: at the model's own depth with the auto-mask and validity
(what the photometric term counts), at the same depth with validity only, and at the true depth
(for a model trained with the true poses as it is, else median-scaled to the model's depth, so
that it fits the poses the model warps with). Every pixel is
then sorted by what dropped it and by its texture (the target's Sobel gradient magnitude, grey
values in ``[0, 1]``, below or above ``--flat``), and for each class the table gives its share
of the pixels, the share that moves (true ``dynamic_mask``) and the three errors:

- ``identity``: the un-warped sources' best error (what the auto-mask compares with);
- ``model``: the warped error at the model's depth;
- ``true depth``: the warped error at the true depth.

A class can teach the depth only where the true depth's error is clearly below the identity
error: there, a better depth is seen by the loss. Where all three are level (flat colour), the
photometric error carries no signal about the depth, counted or not.

    python benchmarks/what_counts.py --checkpoint runs/study/mono_truepose_init8_s0 \\
        [--recipe monodepth2] [--items 16] [--flat 0.02]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import kornia
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # helpers.load_recipe: the recipes are scripts
sys.path.insert(0, str(ROOT / "benchmarks"))  # gate_quality's validation batches

from gate_quality import validation_batches  # noqa: E402
from helpers import load_recipe  # noqa: E402

from dyna_geom.losses import photometric_error  # noqa: E402
from dyna_geom.objective import reprojection_map  # noqa: E402
from dyna_geom.selfsup.loader import load_task  # noqa: E402
from dyna_geom.selfsup.task import split_frames  # noqa: E402

CLASSES = ("counted", "dropped by the auto-mask", "invalid")


def _truth(depth: torch.Tensor, gt: torch.Tensor, rescale: bool) -> torch.Tensor:
    """The true depth, at the model's per-image median scale if ``rescale`` (poses of the
    model's own scale), else as it is (true poses); the model's depth where there is no
    truth."""
    out = depth.clone()
    for b in range(depth.shape[0]):
        valid = gt[b] > 0
        ratio = depth[b][valid].median() / gt[b][valid].median() if rescale else 1.0
        out[b][valid] = gt[b][valid] * ratio
    return out


def _errors(task: Any, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per pixel ``(B, 1, H, W)``: the three errors, the two masks, texture and motion."""
    obj = task.objective
    out, extra = task.compute(batch)
    counted = out.mask  # the finest scale's auto-mask & validity, as the loss counted them
    tgt, srcs = split_frames(batch["image"])
    depth, poses, K = extra["depth"], extra["src_T_tgt"], batch["K"]
    motions = extra["motions"] or [None] * len(srcs)
    model, valid, _ = reprojection_map(
        tgt, srcs, depth, poses, K, motions, None, obj.use_validity, obj.alpha
    )
    truth = _truth(depth, batch["depth"], rescale=task.cfg.pose_source != "ground_truth")
    true_err, _, _ = reprojection_map(
        tgt, srcs, truth, poses, K, motions, None, obj.use_validity, obj.alpha
    )
    identity = torch.cat([photometric_error(s, tgt, obj.alpha) for s in srcs], 1).amin(
        1, keepdim=True
    )
    grey = kornia.color.rgb_to_grayscale(tgt)
    texture = kornia.filters.sobel(grey)
    return {
        "identity": identity, "model": model, "true depth": true_err, "counted": counted,
        "valid": valid, "texture": texture, "moving": batch["dynamic_mask"] > 0.5,
    }  # fmt: skip


def what_counts(recipe: str, checkpoint: str, items: int, flat: float) -> dict[str, Any]:
    """The table's figures: per class and texture, the share of pixels, of moving pixels, and
    the mean of each error."""
    task, cfg = load_task(load_recipe(recipe).SPEC, checkpoint)
    task.eval()
    sums: dict[str, dict[str, float]] = {}
    total = 0.0
    with torch.no_grad():
        for batch in validation_batches(cfg, items):
            e = _errors(task, batch)
            total += e["counted"].numel()
            classes = {
                CLASSES[0]: e["counted"],
                CLASSES[1]: e["valid"] & ~e["counted"],
                CLASSES[2]: ~e["valid"],
            }
            for name, member in classes.items():
                for tex, sel in (("flat", e["texture"] < flat), ("textured", e["texture"] >= flat)):
                    m = member & sel
                    row = sums.setdefault(f"{name}, {tex}", dict.fromkeys(
                        ("pixels", "moving", "identity", "model", "true depth"), 0.0))  # fmt: skip
                    row["pixels"] += float(m.sum())
                    row["moving"] += float((m & e["moving"]).sum())
                    for key in ("identity", "model", "true depth"):
                        row[key] += float(e[key][m].sum())
    return {
        "step": task.step,
        "rows": {
            name: {
                "share": r["pixels"] / total,
                "moving": r["moving"] / max(r["pixels"], 1.0),
                **{k: r[k] / max(r["pixels"], 1.0) for k in ("identity", "model", "true depth")},
            }
            for name, r in sums.items()
        },
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="a run folder or a checkpoint file")
    p.add_argument("--recipe", default="monodepth2", choices=["monodepth2", "dyna_depthformer"])
    p.add_argument("--items", type=int, default=16, help="validation clips (the cpu preset's 16)")
    p.add_argument(
        "--flat", type=float, default=0.02, help="Sobel magnitude below which a pixel is flat"
    )
    a = p.parse_args()
    out = what_counts(a.recipe, a.checkpoint, a.items, a.flat)
    print(f"step {out['step']}")
    print("| pixels | share | moving | identity | model | true depth |")
    print("|---|---|---|---|---|---|")
    for name, r in out["rows"].items():
        print(
            f"| {name} | {r['share']:.3f} | {r['moving']:.3f} | {r['identity']:.4f} "
            f"| {r['model']:.4f} | {r['true depth']:.4f} |"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
