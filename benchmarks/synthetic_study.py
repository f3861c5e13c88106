"""The synthetic-scene study behind docs/results.md and docs/studies/: Dyna-DepthFormer on
several seeds, the Monodepth2 baseline and the motion-field ablation with the same budget, and
the sanity ladder (the same network supervised with the true depth; self-supervised with the
true poses, with aligned poses, with the pose network's alone).

Each run is the recipe's own CLI (``train --preset cpu`` plus overrides), so every number in the
page can be reproduced with one command. Runs whose ``results.json`` exists are not rerun.

    python benchmarks/synthetic_study.py [--runs-dir runs/study] [--only dyna_s0,mono_s0] [--write-only]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

#: the rung-1 field of docs/studies/motion-field.md (benchmarks/motion_rung.py): the head's
#: output relative to the depth, at 10x the paper's scale, the photometric term also on 3
#: coarser levels
FIELD = ["model.motion_field_scaling=depth", "model.motion_scale=0.1", "loss.pyramid_levels=3"]

#: the long runs of the depth-gate study: 4500 steps, the learning-rate drop at epoch 15 of 18
LONG = ["train.max_steps=4500", "task.optim.lr_drop_epoch=15"]
#: rung 3 trains in float32 on every CPU, so that rows from bf16-native and AVX2-only machines
#: compare (its first rows ran on AVX2-only CPUs, where the preset's "auto" is float32)
FLOAT32 = ["train.precision=32"]
#: ... and keeps a checkpoint at every validation, to split its curve by region
KEEP_500 = ["train.keep_every_steps=500"]
#: the true-pose rung: the true poses and a start at their scale (8 m; docs/studies/depth-gates.md)
TRUEPOSE = ["task.pose_source=ground_truth", "model.init_depth=8"]
#: the outlier gate and the ground-contact term of the gated pixels
OUTLIERS = ["task.gate.kind=outliers"]
ORDER = ["task.gate.kind=order"]
INFINITY = ["task.gate.kind=infinity", "task.gate.start_step=500"]
GROUND = ["loss.ground_contact=0.1"]
COSINE = [
    "task.optim.schedule=cosine",
    "task.optim.lr=1e-3",
    "task.optim.warmup_steps=150",
    "train.scheduler_interval=step",
]
GROUND_PLANE = ["task.gate.kind=ground", "task.gate.start_step=500"]
#: the learned gate of the depth-gate study: the ground-plane gate (margin 0.3) from step 500,
#: grown 16 px through uniform colour, and the ground-contact term
SPREAD_GATE = [*GROUND_PLANE, *GROUND, "task.gate.spread_steps=16"]
#: Dynamo-Depth's ground prior on every pixel (no gate): nothing behind the ground plane
BELOW_GROUND = ["loss.below_ground=0.1"]
#: the same term at weight 1, the weight of the rung-3 branch from step 2000
BELOW_GROUND_1 = ["loss.below_ground=1"]
#: ... with the camera height most pixels below the horizon share (robust to a car in front)
BELOW_GROUND_MODE = [*BELOW_GROUND_1, "loss.below_ground_height=mode"]
#: the gate of the pixels the two-view flow places beyond the road (what drives with the
#: camera; computed in the dataset, needs the two-view pose's renders) from step 500, and the
#: ground-contact term that pulls them to their foot
BEYOND_ROAD = ["task.gate.kind=beyond_road", "task.gate.start_step=500", *GROUND]
#: the motion field kept in check: the group-sparsity weight at 5x the paper's 0.01
SPARSE_5 = ["loss.sparsity=0.05"]
#: the structure levers' larger renders: 4x the pixels of the 64x224 test frames, the same
#: aspect ratio (96x336 has it too, but 336 is no multiple of the encoder's stride of 32)
LARGER_RENDERS = ["data.train_height=128", "data.train_width=448"]

#: the pose of the ``cpu_two_view`` presets as overrides of ``cpu``: from geometry, computed in
#: the dataset from 128x448 renders, no alignment, the decoder started at 8 m; with
#: BELOW_GROUND_1 it is the whole preset (``dyna_tv_belowground1_s*``: the main job)
TWO_VIEW = ["data.pose_height=128", "data.pose_width=448", "task.pose_source=two_view",
            "task.alignment.train=false", "task.alignment.test=false", "model.init_depth=8",
            "train.collapse_key=counted"]  # fmt: skip

#: name -> (recipe, overrides, description)
RUNS: dict[str, tuple[str, list[str], str]] = {
    "dyna_s0": ("dyna_depthformer", ["train.seed=0"], "Dyna-DepthFormer, seed 0"),
    "dyna_s1": ("dyna_depthformer", ["train.seed=1"], "Dyna-DepthFormer, seed 1"),
    "dyna_s2": ("dyna_depthformer", ["train.seed=2"], "Dyna-DepthFormer, seed 2"),
    "dyna_nomotion_s0": ("dyna_depthformer", ["train.seed=0", "task.use_motion=false"],
                         "Dyna-DepthFormer without the motion field"),
    "dyna_nomotion_s1": ("dyna_depthformer", ["train.seed=1", "task.use_motion=false"],
                         "Dyna-DepthFormer without the motion field, seed 1"),
    "dyna_noalign_s0": ("dyna_depthformer", ["train.seed=0", "task.alignment.train=false",
                                             "task.alignment.test=false"],
                        "Dyna-DepthFormer, the pose network alone (no alignment)"),
    "dyna_b2_s0": ("dyna_depthformer", ["train.seed=0", "train.batch_size=2", "train.max_steps=3000",
                                        "task.schedule.motion_start_step=1500",
                                        "task.schedule.rotation_only_steps=600"],
                   "Dyna-DepthFormer, batch 2 x 3000 steps (same images), seed 0"),
    "dyna_motion300_s0": ("dyna_depthformer", ["train.seed=0", "task.schedule.motion_start_step=300"],
                          "Dyna-DepthFormer, motion field from step 300, seed 0"),
    "dyna_motion300_s1": ("dyna_depthformer", ["train.seed=1", "task.schedule.motion_start_step=300"],
                          "Dyna-DepthFormer, motion field from step 300, seed 1"),
    "dyna_motion300_s2": ("dyna_depthformer", ["train.seed=2", "task.schedule.motion_start_step=300"],
                          "Dyna-DepthFormer, motion field from step 300, seed 2"),
    "dyna_fp32_s0": ("dyna_depthformer", ["train.seed=0", "train.precision=32",
                                          "train.channels_last=false"],
                     "Dyna-DepthFormer in float32, seed 0"),
    "dyna_bf16_s0": ("dyna_depthformer", ["train.seed=0", "train.precision=bf16",
                                          "train.channels_last=true"],
                     "Dyna-DepthFormer in bf16 + channels-last, seed 0"),
    "dyna_bf16_s1": ("dyna_depthformer", ["train.seed=1", "train.precision=bf16",
                                          "train.channels_last=true"],
                     "Dyna-DepthFormer in bf16 + channels-last, seed 1"),
    "dyna_bf16_s2": ("dyna_depthformer", ["train.seed=2", "train.precision=bf16",
                                          "train.channels_last=true"],
                     "Dyna-DepthFormer in bf16 + channels-last, seed 2"),
    "dyna_truepose_s0": ("dyna_depthformer", ["train.seed=0", "task.pose_source=ground_truth"],
                         "Dyna-DepthFormer, true poses, the paper's field (true-pose rung)"),
    "dyna_truepose_field_s0": ("dyna_depthformer", ["train.seed=0", "task.pose_source=ground_truth", *FIELD],
                               "Dyna-DepthFormer, true poses, the rung-1 field (true-pose rung)"),
    **{f"dyna_{tag}_s{seed}": ("dyna_depthformer", [f"train.seed={seed}", *extra],
                               f"Dyna-DepthFormer (the main job), {what}, seed {seed}")
       for seed in (0, 1, 2)
       for tag, extra, what in (
           ("init8", ["model.init_depth=8"], "the depth decoder started at 8 m"),
           ("init8_cosine", ["model.init_depth=8", *COSINE],
            "started at 8 m, Adam 1e-3 with a 150-step warm-up and a cosine decay"),
           ("belowground1", BELOW_GROUND_1, "the below-ground term 1 (no gate; the gate's rung 4)"),
       )},
    "mono_s0": ("monodepth2", ["train.seed=0"], "Monodepth2 baseline (fully self-supervised)"),
    "mono_noalign_s0": ("monodepth2", ["train.seed=0", "task.alignment.train=false",
                                       "task.alignment.test=false"],
                        "baseline network, the pose network alone (no alignment)"),
    "mono_truepose_s0": ("monodepth2", ["train.seed=0", "task.pose_source=ground_truth"],
                         "baseline network, self-supervised with the true poses"),
    "mono_supervised_s0": ("monodepth2", ["train.seed=0", "task.supervision=depth"],
                           "baseline network, supervised with the true depth (ceiling)"),
    **{f"mono_truepose_{tag}_s{seed}": ("monodepth2", [f"train.seed={seed}", *TRUEPOSE, *extra],
                                        f"baseline network, true poses, {what}, seed {seed}")
       for seed in (0, 1, 2)
       for tag, extra, what in (
           ("init8", [], "the depth decoder started at 8 m"),
           ("init8_pyr3", ["loss.pyramid_levels=3"], "started at 8 m, photometric pyramid of 3 levels"),
           ("init8_smooth1e2", ["loss.depth_smoothness=0.01"], "started at 8 m, depth smoothness 0.01"),
           ("init8_widedec", ["model.decoder_channels=[16,32,64,128,256]"],
            "started at 8 m, full-width depth decoder"),
           ("init8_cosine", COSINE, "started at 8 m, Adam 1e-3 with a 150-step warm-up and a cosine decay"),
           ("init8_smooth2", ["loss.smoothness=second_order"], "started at 8 m, second-order smoothness"),
           ("init8_smooth2_1e2", ["loss.smoothness=second_order", "loss.depth_smoothness=0.01"],
            "started at 8 m, second-order smoothness 0.01"),
           ("init8_smooth1e4", ["loss.depth_smoothness=0.0001"], "started at 8 m, depth smoothness 1e-4"),
           ("init8_decnorm", ["model.decoder_norm=true"], "started at 8 m, GroupNorm in the depth decoder"),
           ("init8_featmetric", ["loss.feature_metric=1"], "started at 8 m, feature-metric loss (weight 1)"),
           ("init8_featmetric5", ["loss.feature_metric=5"], "started at 8 m, feature-metric loss (weight 5)"),
           ("init8_hr128", [*LARGER_RENDERS, "train.max_steps=375", "task.optim.lr_drop_epoch=1"],
            "started at 8 m, trained on 128x448 renders for 375 steps (the pixels of 1500 steps)"),
       )},
    **{f"mono_truepose_long{tag}_s{seed}": ("monodepth2", [f"train.seed={seed}", *TRUEPOSE, *LONG, *extra],
                                            f"baseline network, true poses, 4500 steps{what}, seed {seed}")
       for seed in (0, 1)
       for tag, extra, what in (
           ("", [], ""),
           ("_oracle", ["task.gate.kind=oracle"], ", moving pixels held back (true-mask oracle)"),
           ("_oracle_ground", ["task.gate.kind=oracle", "task.gate.start_step=500", *GROUND],
            ", true-mask oracle from step 500 + ground contact"),
           ("_infinity", INFINITY, ", the infinity gate from step 500"),
           ("_ground_gate", [*GROUND_PLANE, *GROUND],
            ", the ground-plane gate from step 500 + ground contact"),
           ("_ground_gate_m01", [*GROUND_PLANE, *GROUND, "task.gate.ground_margin=0.1"],
            ", the ground-plane gate (margin 0.1) from step 500 + ground contact"),
           ("_ground_gate_m005", [*GROUND_PLANE, *GROUND, "task.gate.ground_margin=0.05"],
            ", the ground-plane gate (margin 0.05) from step 500 + ground contact"),
           ("_ground_gate_spread", SPREAD_GATE,
            ", the ground-plane gate (margin 0.3) grown 16 px through uniform colour from step 500"
            " + ground contact"),
           ("_order_ground", [*ORDER, *GROUND], ", the order gate + ground contact"),
           ("_belowground", BELOW_GROUND, ", the below-ground term 0.1 (no gate)"),
           ("_belowground1", BELOW_GROUND_1, ", the below-ground term 1 (no gate)"),
           ("_belowground1_mode", BELOW_GROUND_MODE,
            ", the below-ground term 1 with the mode's camera height (no gate)"),
           ("_belowground1_mode_m01", [*BELOW_GROUND_MODE, "loss.below_ground_margin=0.1"],
            ", the below-ground term 1 with the mode's camera height, margin 0.1 (no gate)"),
           ("_ground_gate_spread_belowground", [*SPREAD_GATE, *BELOW_GROUND],
            ", the spread gate + ground contact + the below-ground term 0.1"),
           ("_gate", OUTLIERS, ", the outlier gate"),
           ("_gate_ground", [*OUTLIERS, *GROUND], ", the outlier gate + ground contact"),
       )},
    **{f"dyna_long{tag}_s{seed}": ("dyna_depthformer", [f"train.seed={seed}", *LONG, *FLOAT32,
                                                        *KEEP_500, *extra],
                                   f"Dyna-DepthFormer, fully self-supervised, 4500 steps{what}, seed {seed}")
       for seed in (0, 1, 2)
       for tag, extra, what in (
           ("", [], ""),
           ("_gate", SPREAD_GATE, ", the ground-plane gate spread 16 px + ground contact"),
           ("_oracle", ["task.gate.kind=oracle"],
            ", moving pixels held back (true-mask oracle, a diagnostic)"),
           ("_sparse5", SPARSE_5, ", the group-sparsity weight 0.05 (no gate)"),
           ("_belowground1_sparse5", [*BELOW_GROUND_1, *SPARSE_5],
            ", the below-ground term 1 and the group-sparsity weight 0.05 (no gate)"),
           ("_belowground", BELOW_GROUND, ", the below-ground term 0.1 (no gate)"),
           ("_belowground1", BELOW_GROUND_1, ", the below-ground term 1 (no gate)"),
           ("_belowground1_mode", BELOW_GROUND_MODE,
            ", the below-ground term 1 with the mode's camera height (no gate)"),
       )},
    **{f"dyna_truepose_long_gate_s{seed}": ("dyna_depthformer", [f"train.seed={seed}", *TRUEPOSE, *LONG,
                                                                  "task.gate.kind=field"],
                                             f"Dyna-DepthFormer, true poses, 4500 steps, the field gate, seed {seed}")
       for seed in (0, 1)},
    **{f"dyna_tv{tag}_s{seed}": ("dyna_depthformer", [f"train.seed={seed}", *TWO_VIEW, *extra],
                                 f"Dyna-DepthFormer, the two-view pose{text}, seed {seed}")
       for seed in (0, 1, 2)
       for tag, extra, text in (
           ("", [], ""),
           ("_nomotion", ["task.use_motion=false"], ", no motion field"),
           ("_belowground1", BELOW_GROUND_1, ", the below-ground term 1"),
           ("_oracle", ["task.gate.kind=oracle"], ", the true-mask oracle (a diagnostic)"),
           ("_belowground1_nomotion", [*BELOW_GROUND_1, "task.use_motion=false"],
            ", the below-ground term 1, no motion field"),
           ("_belowground1_spread", [*BELOW_GROUND_1, *SPREAD_GATE],
            ", the below-ground term 1, the spread ground-plane gate + ground contact"),
           ("_belowground1_oracle", [*BELOW_GROUND_1, "task.gate.kind=oracle"],
            ", the below-ground term 1, the true-mask oracle (a diagnostic)"),
           ("_belowground1_oracle_ground",
            [*BELOW_GROUND_1, "task.gate.kind=oracle", "task.gate.start_step=500", *GROUND],
            ", the below-ground term 1, the true-mask oracle from step 500 + ground contact"),
           ("_belowground1_beyondroad", [*BELOW_GROUND_1, *BEYOND_ROAD],
            ", the below-ground term 1, the beyond-road gate from step 500 + ground contact"),
           ("_belowground1_beyondroad_nomotion",
            [*BELOW_GROUND_1, *BEYOND_ROAD, "task.use_motion=false"],
            ", the below-ground term 1, the beyond-road gate + ground contact, no motion field"),
           ("_belowground1_beyondroad_sparse5", [*BELOW_GROUND_1, *BEYOND_ROAD, *SPARSE_5],
            ", the below-ground term 1, the beyond-road gate + ground contact, sparsity 0.05"),
           ("_belowground1_beyondroad_motion750",
            [*BELOW_GROUND_1, *BEYOND_ROAD, "task.schedule.motion_start_step=750"],
            ", the below-ground term 1, the beyond-road gate + ground contact, the field from step 750"),
           ("_belowground1_beyondroad_long", [*BELOW_GROUND_1, *BEYOND_ROAD, *LONG, *KEEP_500],
            ", the below-ground term 1, the beyond-road gate + ground contact, 4500 steps"),
           ("_belowground1_beyondroad_long_oracle",
            [*BELOW_GROUND_1, *LONG, *KEEP_500, "task.gate.kind=oracle", "task.gate.start_step=500",
             *GROUND],
            ", the below-ground term 1, the true-mask oracle + ground contact, 4500 steps"),
           ("_belowground1_long_oracle500",
            [*BELOW_GROUND_1, *LONG, *KEEP_500, "task.gate.kind=oracle", "task.gate.start_step=500"],
            ", the below-ground term 1, the true-mask oracle from step 500 (no contact), 4500 steps"),
           ("_belowground1_long", [*BELOW_GROUND_1, *LONG, *KEEP_500],
            ", the below-ground term 1, 4500 steps (rung 3's control)"),
           ("_belowground1_long_oracle", [*BELOW_GROUND_1, *LONG, *KEEP_500, "task.gate.kind=oracle"],
            ", the below-ground term 1, 4500 steps, the true-mask oracle (rung 3's oracle)"),
       )},
    **{f"mono_tv{tag}_s{seed}": ("monodepth2", [f"train.seed={seed}", *TWO_VIEW, *extra],
                                 f"Monodepth2 baseline, the two-view pose{text}, seed {seed}")
       for seed in (0, 1, 2)
       for tag, extra, text in (
           ("", [], ""),
           ("_belowground1", BELOW_GROUND_1, ", the below-ground term 1"),
           ("_belowground1_beyondroad", [*BELOW_GROUND_1, *BEYOND_ROAD],
            ", the below-ground term 1, the beyond-road gate + ground contact"),
       )},
}  # fmt: skip

_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _command(name: str, runs_dir: Path) -> list[str]:
    recipe, overrides, _ = RUNS[name]
    return [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), "train", "--preset", "cpu",
            "--run-dir", str(runs_dir / name), "--overwrite", "train.progress=false", *overrides]  # fmt: skip


def _failure(name: str, code: int, runs_dir: Path) -> str:
    """The driver's line for a run that exited with ``code``: a run stopped by SIGTERM or
    Ctrl-C (exit 143 or 130) wrote a checkpoint and its resume command to its log."""
    log = runs_dir / f"{name}.log"
    if code in (128 + signal.SIGTERM, 128 + signal.SIGINT):
        return (
            f"run {name} was stopped (exit {code}); it resumes with the command at the end of {log}"
        )
    return f"run {name} failed (exit {code}), see {log}"


def run_all(names: list[str], runs_dir: Path, parallel: int = 1) -> dict[str, dict[str, Any]]:
    """Run what is missing, ``parallel`` at a time (each with ``OMP_NUM_THREADS`` threads)."""
    todo = [n for n in names if not (runs_dir / n / "results.json").is_file()]
    runs_dir.mkdir(parents=True, exist_ok=True)
    while todo:
        wave, todo = todo[:parallel], todo[parallel:]
        procs = []
        for name in wave:
            cmd = _command(name, runs_dir)
            print("+", " ".join(cmd), flush=True)
            log = open(runs_dir / f"{name}.log", "w")  # noqa: SIM115 - closed below
            procs.append(
                (
                    name,
                    subprocess.Popen(cmd, cwd=ROOT, env={**os.environ}, stdout=log, stderr=log),
                    log,
                    time.perf_counter(),
                )
            )
        for name, proc, log, t0 in procs:
            code = proc.wait()
            log.close()
            if code != 0:
                raise RuntimeError(_failure(name, code, runs_dir))
            print(f"  {name}: {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    return {n: json.loads((runs_dir / n / "results.json").read_text()) for n in names}


def _row(label: str, m: dict[str, float]) -> str:
    return f"| {label} | " + " | ".join(f"{m[k]:.3f}" for k in _KEYS) + " |"


def _pose(res: dict[str, Any]) -> dict[str, Any] | None:
    """The run's pose figures: from ``results.json`` or, for runs older than the pose
    evaluation, from the ``evaluate`` output ``eval_test_pose.json`` of the same checkpoint."""
    return res.get("pose") or res.get("_pose_from_evaluate")


def _region(summary: dict[str, Any], region: str) -> dict[str, float]:
    """One row of a model's summary, each a per-image mean: ``overall`` (all pixels),
    ``static`` (the pixels that are not moving objects) or ``dynamic`` (the moving objects)."""
    if region == "overall":
        return summary["metrics"]
    if region == "static":
        return summary["static"]["per_image"]
    return summary["region"]["per_image"]


def write_page(results: dict[str, dict[str, Any]], path: Path) -> None:
    head = "| model | AbsRel | SqRel | RMSE | RMSE_log | δ<1.25 | δ<1.25² | δ<1.25³ |\n|---|---|---|---|---|---|---|---|"
    lines = ["# Results on the synthetic dynamic scenes", "",
             "Generated by `python benchmarks/synthetic_study.py` from the runs' `results.json` "
             "(CPU preset, 2 cores; test split of 200 frames; median scaling; caps 1e-3..80 m).", ""]  # fmt: skip
    for region, title in (
        ("overall", "All pixels"),
        ("static", "Static scene (the pixels that are not moving objects)"),
        ("dynamic", "Dynamic objects (per-image mean)"),
    ):
        lines += [f"## {title}", "", head]
        for name, res in results.items():
            lines.append(_row(RUNS[name][2], _region(res["trained"], region)))
        first = next(iter(results.values()))
        for key, label in (
            ("untrained", "the same network before training"),
            ("row_prior", "row-only prior"),
        ):
            lines.append(_row(label, _region(first[key], region)))
        lines.append("")
    poses: dict[str, dict[str, Any] | None] = {}
    for n, res in results.items():
        poses[n] = _pose(res)
        if res.get("pose_network") is not None:
            poses[f"{n}:network"] = res["pose_network"]
    if any(v is not None for v in poses.values()):
        lines += ["## Ego-motion of the pose network ((t, t-1) test pairs)", "",
                  "| model | rotation error (deg) | true rotation (deg) | direction error (deg) "
                  "| speed correlation | speed-ratio std/median | true speeds std/median |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, pose in poses.items():
            if pose is not None:
                run, _, part = name.partition(":")
                label = RUNS[run][2] + (", the pose network alone" if part else "")
                lines.append(
                    f"| {label} | {pose['rot_deg_median']:.2f} | "
                    f"{pose['gt_rot_deg_median']:.2f} | {pose['dir_deg_median']:.2f} | "
                    f"{pose['speed_corr']:.2f} | {pose['speed_ratio_spread']:.2f} | "
                    f"{pose['gt_speed_spread']:.2f} |"
                )
        lines.append("")
    lines += ["## Run times", "", "| run | steps | minutes |", "|---|---|---|"]
    for name, res in results.items():
        lines.append(
            f"| {RUNS[name][2]} | {res['train']['steps']} | {res['train']['seconds'] / 60:.1f} |"
        )
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs-dir", default="runs/study")
    p.add_argument(
        "--parallel", type=int, default=1, help="runs at a time (set OMP_NUM_THREADS to match)"
    )
    p.add_argument("--only", default=None, help="comma-separated run names")
    p.add_argument(
        "--write-only", action="store_true", help="only rewrite the page from existing runs"
    )
    p.add_argument(
        "--output", default=None, help="markdown table path (default: RUNS_DIR/results_table.md)"
    )
    a = p.parse_args()
    names = a.only.split(",") if a.only else list(RUNS)
    runs_dir = Path(a.runs_dir)
    if a.write_only:
        results = {n: json.loads((runs_dir / n / "results.json").read_text())
                   for n in names if (runs_dir / n / "results.json").is_file()}  # fmt: skip
    else:
        results = run_all(names, runs_dir, a.parallel)
    for name, res in results.items():
        extra = runs_dir / name / "eval_test_pose.json"
        if res.get("pose") is None and extra.is_file():
            res["_pose_from_evaluate"] = json.loads(extra.read_text()).get("pose")
    output = Path(a.output) if a.output else runs_dir / "results_table.md"
    write_page(results, output)
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
