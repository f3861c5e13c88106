"""The two recipes: train + evaluate on the smoke preset, every ablation switch, bad input."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch
from helpers import load_recipe

from dyna_geom.engine.config import ConfigError, apply_overrides
from dyna_geom.engine.trainer import StepInfo
from dyna_geom.nn import CoarseDepthHead, DeformableSelfAttention, TemporalCrossAttention
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.task import SelfSupervisedDepthTask

ROOT = Path(__file__).resolve().parents[2]


DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")
STEP0 = StepInfo(epoch=0, step=0, batch_in_epoch=0, steps_per_epoch=1, rank=0, world_size=1)


def _batch(cfg: Any, n: int = 2) -> dict[str, torch.Tensor]:
    ds = build_dataset(cfg.data, "train")
    items = [ds[i] for i in range(n)]
    return {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "depth")}


@pytest.fixture(scope="module", params=["dyna_depthformer", "monodepth2"])
def trained_run(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> tuple[ModuleType, Path]:
    mod = DYNA if request.param == "dyna_depthformer" else MONO
    run = tmp_path_factory.mktemp(request.param)
    assert mod.main(mod.SPEC, ["train", "--preset", "smoke", "--run-dir", str(run)]) == 0
    return mod, run


@pytest.mark.slow
def test_train_writes_run_folder_and_results(trained_run: tuple[ModuleType, Path]) -> None:
    mod, run = trained_run
    for name in ("config.yaml", "final.pt", "train.csv", "val.csv", "results.json", "results.txt"):
        assert (run / name).is_file(), name
    assert list((run / "pictures").glob("*.png"))
    res = json.loads((run / "results.json").read_text())
    for model in ("trained", "untrained", "row_prior"):
        m = res[model]["metrics"]
        assert set(m) >= {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}
        assert all(v == v for v in m.values())  # no NaN
        assert res[model]["region"]["num_images"] > 0  # dynamic-object rows exist
        static = res[model]["static"]  # the pixels outside the moving objects
        assert static["num_images"] == res[model]["num_images"]
        assert static["num_pixels"] + res[model]["region"]["num_pixels"] == res[model]["num_pixels"]
        assert all(v == v for v in static["per_image"].values())
        assert set(static["per_image"]) == set(m) == set(static["pixel_weighted"])
    assert res["train"]["steps"] == 3
    for key in ("pose", "untrained_pose"):  # the pose network against the true poses
        pose = res[key]
        assert pose["num_pairs"] == res["trained"]["num_images"]
        assert 0.0 <= pose["rot_deg_median"] < 180.0 and pose["gt_rot_deg_median"] > 0.0
        assert -1.0 <= pose["speed_corr"] <= 1.0 and pose["gt_speed_spread"] > 0.0
    if not hasattr(SelfSupervisedDepthTask, "test_pose"):  # the network's pose is the one used
        assert res["pose_network"] == res["pose"]
    assert res["protocol"]["protocol"] == "none" and "versions" in res
    table = (run / "results.txt").read_text()
    assert "AbsRel" in table
    for model in (f"{mod.SPEC.name} (trained)", "untrained (same network)", "row prior"):
        regions = [line.split()[-8] for line in table.splitlines() if line.startswith(model)]
        assert regions[:2] == ["overall", "static"] and "dynamic" in regions, regions


@pytest.mark.slow
def test_evaluate_reloads_the_trained_model(
    trained_run: tuple[ModuleType, Path], tmp_path: Path
) -> None:
    mod, run = trained_run
    out = tmp_path / "eval.json"
    assert mod.main(mod.SPEC, ["evaluate", "--checkpoint", str(run), "--output", str(out)]) == 0
    ev = json.loads(out.read_text())
    trained = json.loads((run / "results.json").read_text())["trained"]["metrics"]
    assert ev["metrics"]["metrics"]["abs_rel"] == pytest.approx(trained["abs_rel"], rel=1e-6)
    pose = json.loads((run / "results.json").read_text())["pose"]
    assert ev["pose"]["speed_corr"] == pytest.approx(pose["speed_corr"], rel=1e-6, abs=1e-9)
    assert ev["metrics"]["static"]["num_images"] == ev["metrics"]["num_images"]


@pytest.mark.slow
def test_evaluate_reports_test_time_pose_and_pose_network(
    trained_run: tuple[ModuleType, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A task with ``test_pose`` (here: the network's pose, shifted sideways) is scored on it;
    the pose network alone is reported beside it."""
    mod, run = trained_run
    calls: list[tuple[tuple[int, ...], tuple[int, ...], int]] = []

    def test_pose(self, image_tgt, image_src, K, offset):  # type: ignore[no-untyped-def]
        calls.append((tuple(image_tgt.shape), tuple(K.shape), offset))
        src_T_tgt = self.motion_net.pose(image_tgt, image_src, source_before_target=True)
        return src_T_tgt + torch.tensor(
            [[0.0, 0, 0, 0.3], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
        )

    monkeypatch.setattr(SelfSupervisedDepthTask, "test_pose", test_pose, raising=False)
    out = tmp_path / "eval.json"
    capsys.readouterr()
    assert mod.main(mod.SPEC, ["evaluate", "--checkpoint", str(run), "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    ev = json.loads(out.read_text())
    network = json.loads((run / "results.json").read_text())["pose_network"]
    assert calls and all(c[1][1:] == (3, 3) and c[2] == -1 for c in calls)
    assert sum(c[0][0] for c in calls) == ev["pose"]["num_pairs"]
    assert ev["pose_network"]["dir_deg_median"] == pytest.approx(
        network["dir_deg_median"], rel=1e-6
    )
    assert ev["pose"]["dir_deg_median"] != pytest.approx(network["dir_deg_median"], rel=1e-3)
    lines = [line for line in printed.splitlines() if "(t, t-1) pairs" in line]
    assert [line.split(",")[0] for line in lines] == ["ego-motion", "pose network alone"]


# ---------------------------------------------------------------- ablation switches
def _has(module: torch.nn.Module, kind: type) -> bool:
    return any(isinstance(m, kind) for m in module.modules())


@pytest.mark.parametrize(
    ("overrides", "absent"),
    [
        (["model.cross_attention=false"], [TemporalCrossAttention, CoarseDepthHead]),
        (["model.self_attention=false"], [DeformableSelfAttention]),
        (["model.cross_attention=false", "model.self_attention=false"],
         [TemporalCrossAttention, DeformableSelfAttention, CoarseDepthHead]),
        (["task.use_motion=false"], []),
        (["task.refine_iterations=0"], []),
        (["loss.automask=false"], []),
        (["model.num_points=1"], []),
    ],
)  # fmt: skip
def test_ablation_switch_builds_runs_and_removes(overrides: list[str], absent: list[type]) -> None:
    cfg = apply_overrides(DYNA.smoke(), overrides)
    torch.manual_seed(0)
    task = DYNA.build_task(cfg)
    for kind in absent:
        assert not _has(task, kind), f"{kind.__name__} still present with {overrides}"
    if "model.cross_attention=false" in overrides and "model.self_attention=false" in overrides:
        assert not hasattr(task.depth_net, "proj_in")  # the baseline encoder-decoder
    batch = _batch(cfg)
    calls: list[int] = []
    real = task.motion_net.motion_field
    task.motion_net.motion_field = lambda *a: calls.append(1) or real(*a)  # type: ignore[method-assign]
    loss, terms = task.training_step(batch, STEP0)
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in task.depth_net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    if "task.use_motion=false" in overrides or "task.refine_iterations=0" in overrides:
        assert not calls  # no motion-field pass: rigid warps only
        assert terms["sparsity"] == 0.0
    else:
        assert len(calls) == cfg.task.refine_iterations * (len(cfg.data.frame_ids) - 1)
    if "loss.automask=false" in overrides:
        assert terms["counted"] == 1.0 or terms["counted"] > 0.9  # only validity masks pixels
    if "model.num_points=1" in overrides:
        assert task.depth_net.cross.attention.num_points == 1


def test_memory_lean_options_are_on_in_the_paper_presets() -> None:
    for cfg in (DYNA.paper(), DYNA.paper_kitti(), DYNA.paper_cityscapes()):
        assert cfg.model.checkpoint_encoder and cfg.model.checkpoint_refinement, cfg.preset
    for cfg in (DYNA.cpu(), DYNA.smoke()):
        assert not (cfg.model.checkpoint_encoder or cfg.model.checkpoint_refinement), cfg.preset


def test_memory_lean_options_give_the_same_loss_gradients_and_buffers() -> None:
    """One training step of the whole task (smoke preset, motion field on, 2 refinement passes,
    float32) with the depth encoder's blocks and the refinement passes checkpointed and
    without: the loss terms, every parameter's gradient and every buffer (BatchNorm running
    statistics) are exactly equal (``torch.equal``, no tolerance)."""
    runs = []
    for flag in ("false", "true"):
        overrides = [f"model.checkpoint_encoder={flag}", f"model.checkpoint_refinement={flag}"]
        cfg = apply_overrides(DYNA.smoke(), [*overrides, "task.refine_iterations=2"])
        torch.manual_seed(0)
        task = DYNA.build_task(cfg).train()
        assert task.depth_net.encoder.checkpoint_blocks == (flag == "true")
        assert task.motion_net.checkpoint_refinement == (flag == "true")
        batch = _batch(cfg)
        torch.manual_seed(1)
        at_motion = dataclasses.replace(STEP0, step=cfg.task.schedule.motion_start_step)
        loss, terms = task.training_step(batch, at_motion)
        loss.backward()
        grads = {n: p.grad for n, p in task.named_parameters() if p.grad is not None}
        buffers = {n: b.clone() for n, b in task.named_buffers()}
        runs.append((loss.detach(), terms, grads, buffers))
    (loss_a, terms_a, grads_a, bufs_a), (loss_b, terms_b, grads_b, bufs_b) = runs
    assert torch.equal(loss_a, loss_b) and terms_a == terms_b
    assert grads_a.keys() == grads_b.keys() and any(
        n.startswith("motion_net.motion_head") for n in grads_a
    )
    for name in grads_a:
        assert torch.equal(grads_a[name], grads_b[name]), name
    for name in bufs_a:
        assert torch.equal(bufs_a[name], bufs_b[name]), name


def test_points_and_heads_reach_the_attention() -> None:
    cfg = apply_overrides(DYNA.smoke(), ["model.num_points=8", "model.num_heads=4"])
    task = DYNA.build_task(cfg)
    assert task.depth_net.cross.attention.num_points == 8
    assert task.depth_net.refine.attention.num_heads == 4


def test_monodepth2_is_single_frame_at_test_time() -> None:
    cfg = MONO.smoke()
    task = MONO.build_task(cfg)
    assert not _has(task, TemporalCrossAttention) and cfg.data.test_frame_ids == (0,)
    batch = _batch(cfg)
    depth = task.predict_batch({"image": batch["image"][:, :1], "K": batch["K"]})
    assert depth.shape == (2, 1, cfg.data.height, cfg.data.width) and bool((depth > 0).all())


def test_dyna_uses_the_previous_frame_at_test_time() -> None:
    cfg = DYNA.smoke()
    torch.manual_seed(0)
    task = DYNA.build_task(cfg).eval()
    # make the attention matter: the zero-initialised output projection otherwise hides it
    torch.nn.init.normal_(task.depth_net.proj_out.weight, std=0.1)
    batch = _batch(cfg)
    two = {"image": batch["image"][:, :2], "K": batch["K"]}
    d1 = task.predict_batch(two)
    swapped = {
        "image": torch.stack([batch["image"][:, 0], batch["image"][:, 2]], 1),
        "K": batch["K"],
    }
    d2 = task.predict_batch(swapped)
    assert (d1 - d2).abs().max() > 0  # the source frame changes the prediction


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--preset", "nope"], "unknown preset 'nope'"),
        (["train", "--preset", "smoke", "model.num_pointz=2"], "num_pointz"),
        (["train", "--preset", "smoke", "data.height=70"], "multiples of 32"),
        (
            ["train", "--preset", "smoke", "data.dataset=kitti", "data.root=/does/not/exist"],
            "does not exist",
        ),
        (["evaluate", "--checkpoint", "/does/not/exist.pt"], "checkpoint not found"),
    ],
)
def test_bad_input_is_one_line_error(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert DYNA.main(DYNA.SPEC, argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and err.startswith("error:")


def test_unknown_key_raises_config_error() -> None:
    with pytest.raises(ConfigError, match="num_pointz"):
        apply_overrides(DYNA.smoke(), ["model.num_pointz=2"])


def test_monodepth2_refuses_motion() -> None:
    with pytest.raises(ValueError, match="use_motion"):
        MONO.build_task(apply_overrides(MONO.smoke(), ["task.use_motion=true"]))


# ---------------------------------------------------------------- sanity-ladder options
def test_true_pose_option_bypasses_the_pose_network() -> None:
    cfg = apply_overrides(DYNA.smoke(), ["task.pose_source=ground_truth"])
    task = DYNA.build_task(cfg)
    batch = _batch(cfg)
    ds = build_dataset(cfg.data, "train")
    batch["pose"] = torch.stack([ds[i]["pose"] for i in range(2)])
    task.motion_net.pose = lambda *a, **k: pytest.fail("pose network called")  # type: ignore[method-assign]
    loss, _ = task.training_step(batch, STEP0)
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="needs batch\\['pose'\\]"):
        task.training_step({k: v for k, v in batch.items() if k != "pose"}, STEP0)
    # test time uses the true pose too: the depth network's cross-attention gets exactly it
    task.eval()
    seen: list[torch.Tensor] = []
    forward = task.depth_net.forward

    def spy(image_tgt, images_src, src_T_tgt, K):  # type: ignore[no-untyped-def]
        seen.extend(src_T_tgt)
        return forward(image_tgt, images_src, src_T_tgt, K)

    task.depth_net.forward = spy  # type: ignore[method-assign]
    test = {"image": batch["image"][:, :2], "K": batch["K"], "pose": batch["pose"][:, :1]}
    depth = task.predict_batch(test)
    assert depth.shape == (2, 1, *batch["image"].shape[-2:]) and len(seen) == 1
    assert torch.equal(seen[0], batch["pose"][:, 0])
    with pytest.raises(ValueError, match="at test time"):
        task.predict_batch({k: v for k, v in test.items() if k != "pose"})


def test_depth_supervision_option_trains_on_ground_truth() -> None:
    cfg = apply_overrides(MONO.smoke(), ["task.supervision=depth"])
    torch.manual_seed(0)
    task = MONO.build_task(cfg)
    batch = _batch(cfg)
    opt = torch.optim.Adam(task.parameters(), lr=1e-3)
    losses = []
    for _ in range(5):
        loss, terms = task.training_step(batch, STEP0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert "silog" in terms and losses[-1] < losses[0]


@pytest.mark.slow
def test_training_is_reproducible_on_cpu(
    trained_run: tuple[ModuleType, Path], tmp_path: Path
) -> None:
    mod, run = trained_run
    again = tmp_path / "again"
    assert (
        mod.main(mod.SPEC, ["train", "--preset", "smoke", "--no-eval", "--run-dir", str(again)])
        == 0
    )
    first = (run / "train.csv").read_text().splitlines()
    second = (again / "train.csv").read_text().splitlines()
    cols = first[0].split(",")
    keep = [i for i, c in enumerate(cols) if c not in ("img_per_s",)]  # wall-clock column differs

    def rows(lines: list[str]) -> list[list[str]]:
        return [[r.split(",")[i] for i in keep] for r in lines]

    assert rows(first) == rows(second)


def test_existing_run_folder_is_refused_before_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest.pt").write_bytes(b"x")
    assert DYNA.main(DYNA.SPEC, ["train", "--preset", "smoke", "--run-dir", str(tmp_path)]) == 2
    assert "--resume latest" in capsys.readouterr().err


@pytest.mark.parametrize("recipe", [MONO, DYNA], ids=["monodepth2", "dyna_depthformer"])
def test_validation_metrics_follow_the_eval_config(recipe: ModuleType) -> None:
    """The task's validation metrics use the recipe's ``EvalConfig`` (one definition of the
    range): capping predictions at 2 m changes them."""
    torch.manual_seed(0)
    cfg = recipe.smoke()
    capped = apply_overrides(cfg, ["eval.max_depth=2.0", "eval.median_scaling=false"])
    batch = _batch(cfg)
    task = recipe.build_task(cfg).eval()
    ev = task.evaluator()
    assert (ev.min_depth, ev.max_depth) == (cfg.eval.min_depth, cfg.eval.max_depth)
    with torch.no_grad():
        base = task.validation_step(batch)
        task.evaluator = recipe.build_task(capped).evaluator
        assert task.evaluator().max_depth == 2.0
        other = task.validation_step(batch)
    assert base["val_abs_rel"] != other["val_abs_rel"]
