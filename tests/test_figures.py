"""The figures script (``benchmarks/make_figures.py``) on two smoke runs trained here.

One module fixture trains the smoke presets of both recipes (3 steps each, a log row and a
validation every step, so the curves have several points); the script's ``main`` then writes
both PNGs. Checked: sizes and panel counts, that the three networks' depth panels differ, that
every depth panel and the scale bar use one colour range, and that the untrained column is the
main job's "untrained (same network)".
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import load_recipe, load_script

from dyna_geom import DepthPredictor
from dyna_geom.engine.plots import PALETTE
from dyna_geom.engine.visualize import colorize_depth
from dyna_geom.selfsup.builders import build_dataset
from dyna_geom.selfsup.configs import EvalConfig
from dyna_geom.selfsup.evaluation import evaluate_depth

ROOT = Path(__file__).resolve().parents[1]
FRAMES = [0, 1, 2, 3]


FIG = load_script("benchmarks/make_figures.py")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A Dyna-DepthFormer and a Monodepth2 smoke run folder."""
    root = tmp_path_factory.mktemp("figure_runs")
    out = []
    for name in ("dyna_depthformer", "monodepth2"):
        recipe, run = load_recipe(name), root / name
        argv = ["train", "--preset", "smoke", "--run-dir", str(run)]
        argv += ["train.log_every=1", "train.val_every_steps=1"]
        assert recipe.main(recipe.SPEC, argv) == 0
        out.append(run)
    return out[0], out[1]


@pytest.fixture(scope="module")
def figure(runs: tuple[Path, Path]) -> object:
    return FIG.depth_comparison(runs[0], runs[1], FRAMES, device="cpu")


@pytest.mark.timeout(180)
def test_main_writes_both_pngs(runs: tuple[Path, Path], figure: object, tmp_path: Path) -> None:
    argv = ["--dyna", str(runs[0]), "--baseline", str(runs[1]), "--output", str(tmp_path)]
    assert FIG.main([*argv, "--device", "cpu"]) == 0
    depth = cv2.imread(str(tmp_path / "depth_comparison.png"))
    curves = cv2.imread(str(tmp_path / "learning_curves.png"))
    assert depth is not None and curves is not None
    assert depth.shape == figure.image.shape  # type: ignore[attr-defined]
    h, w = FIG.CHART_SIZE
    assert curves.shape == (h, 2 * w + 12, 3)


def test_depth_figure_has_a_panel_per_frame_and_column(figure: object) -> None:
    boxes, zoom = figure.boxes, figure.zoom  # type: ignore[attr-defined]
    assert len(boxes) == len(FRAMES) and all(len(r) == len(FIG.COLUMNS) == 5 for r in boxes)
    for row in boxes:
        for y0, x0, y1, x1 in row:
            assert (y1 - y0, x1 - x0) == (64 * zoom, 96 * zoom)  # the smoke size, enlarged
    image_h, image_w = figure.image.shape[:2]  # type: ignore[attr-defined]
    assert boxes[-1][-1][2] < image_h and boxes[-1][-1][3] <= image_w


def _panel(figure: object, r: int, c: int) -> np.ndarray:
    y0, x0, y1, x1 = figure.boxes[r][c]  # type: ignore[attr-defined]
    return figure.image[y0:y1, x0:x1]  # type: ignore[attr-defined]


def test_depth_panels_differ_between_models(figure: object) -> None:
    # after 3 steps the median-scaled depths of the smoke runs are nearly flat: they differ in
    # value in every frame, and in colour (8 bits) in some frames
    coloured = 0
    for r in range(len(FRAMES)):
        true, dyna, base, untrained = figure.depths[r]  # type: ignore[attr-defined]
        assert not np.allclose(dyna, base) and not np.allclose(dyna, untrained)
        assert not np.allclose(base, untrained)
        assert np.isfinite(dyna).all() and (dyna > 0).all()
        panels = [_panel(figure, r, c) for c in (2, 3, 4)]
        coloured += sum((a != b).any() for a, b in zip(panels, panels[1:] + panels[:1]))
        assert not (_panel(figure, r, 1) == panels[0]).all()  # the true depth is no flat map
    assert coloured >= 1


def test_one_colour_range_for_every_depth_panel_and_the_bar(figure: object) -> None:
    near, far = figure.depth_range  # type: ignore[attr-defined]
    assert 0 < near < far
    zoom = figure.zoom  # type: ignore[attr-defined]
    for r in range(len(FRAMES)):
        for c in range(1, 5):
            depth = figure.depths[r][c - 1]  # type: ignore[attr-defined]
            expected = colorize_depth(depth, depth_range=(near, far), colormap=FIG.COLORMAP)
            shown = _panel(figure, r, c)[::zoom, ::zoom]
            np.testing.assert_array_equal(shown, expected)
    # the same depth gets the same colour in every panel: the sky is black, and the colours of
    # the range's ends are the ends of the scale bar below the grid
    true = figure.depths[2][0]  # type: ignore[attr-defined]
    assert (_panel(figure, 2, 1)[::zoom, ::zoom][true == 0] == 0).all()
    below = figure.image[figure.boxes[-1][0][2] :]  # type: ignore[attr-defined]
    for end in (near, far):
        colour = colorize_depth(np.array([[end]]), depth_range=(near, far), colormap=FIG.COLORMAP)
        assert (below == colour[0, 0]).all(axis=-1).sum() >= 10


def test_untrained_column_is_the_main_jobs_untrained_network(runs: tuple[Path, Path]) -> None:
    data, protocol = FIG.run_config(runs[0])
    predictor = DepthPredictor.from_checkpoint(runs[0], device="cpu", untrained=True)
    assert predictor.task.step == 0
    summary = evaluate_depth(predictor.task.predict_batch, build_dataset(data, "test"), protocol)
    stored = json.loads((runs[0] / "results.json").read_text())["untrained"]["metrics"]
    assert summary.summary()["metrics"]["abs_rel"] == pytest.approx(stored["abs_rel"], rel=1e-9)


def test_learning_curves_draw_every_loss_term_and_the_val_abs_rel(runs: tuple[Path, Path]) -> None:
    train = FIG.read_csv(runs[0] / "train.csv")
    val = FIG.read_csv(runs[0] / "val.csv")
    assert len(train["step"]) >= 3 and len(val["val_abs_rel"]) >= 3
    image = FIG.learning_curves(runs[0])
    w = FIG.CHART_SIZE[1]
    left, right = image[:, :w], image[:, w + 12 :]

    def has(img: np.ndarray, colour: tuple[int, int, int]) -> bool:
        return bool((img == np.array(colour, np.uint8)).all(axis=-1).any())

    terms = [k for k in FIG.LOSS_TERMS if k in train]
    assert len(terms) == 5
    assert all(has(left, PALETTE[i]) for i in range(len(terms)))
    assert has(right, PALETTE[0]) and not has(right, PALETTE[1])


def test_median_scaled_undoes_a_global_scale_and_clamps() -> None:
    gt = torch.tensor([[2.0, 4.0], [0.0, 90.0]])
    out = FIG.median_scaled(3.0 * gt + 1e-3, gt, EvalConfig(min_depth=1e-3, max_depth=80.0))
    np.testing.assert_allclose(out[0], [2.0, 4.0], rtol=1e-3)
    assert out[1, 1] == 80.0 and out[1, 0] > 0


def test_bad_frames_are_one_line_errors(runs: tuple[Path, Path]) -> None:
    with pytest.raises(ValueError, match="has 4 items"):
        FIG.depth_comparison(runs[0], runs[1], [0, 9], device="cpu")
    with pytest.raises(SystemExit):
        FIG.parse_args(["--dyna", "a", "--baseline", "b", "--output", "c", "--frames", "x"])


def test_compare_writes_one_column_per_run(
    runs: tuple[Path, Path], figure: object, tmp_path: Path
) -> None:
    """``--compare``: the same rows as the depth comparison, a column per labelled run; the
    depth panels are those of the two-run figure (the same predictions, to float32 round-off
    between batch sizes)."""
    compare = f"with gate={runs[0]},without={runs[1]}"
    argv = ["--compare", compare, "--frames", "0,1", "--output", str(tmp_path), "--device", "cpu"]
    assert FIG.main(argv) == 0
    assert cv2.imread(str(tmp_path / "comparison.png")) is not None
    two = FIG.runs_comparison([("a", runs[0]), ("b", runs[1])], [0, 1], "cpu")
    assert all(len(r) == 4 for r in two.boxes)  # input, truth, a, b (no untrained column)
    for i in range(2):
        for col in range(3):
            np.testing.assert_allclose(two.depths[i][col], figure.depths[i][col], rtol=1e-4)  # type: ignore[attr-defined]
    for bad in ("a", "=x", "a=", ""):
        with pytest.raises(SystemExit):
            FIG.parse_args(["--compare", bad, "--output", "c"])
    with pytest.raises(SystemExit):
        FIG.parse_args(["--dyna", "a", "--output", "c"])  # --baseline missing


def test_curves_draw_one_chart_per_group_and_a_line_per_run(
    runs: tuple[Path, Path], tmp_path: Path
) -> None:
    """``--curves`` (repeatable): the validation AbsRel of labelled runs, a chart per flag; a
    run without validation is listed, not drawn."""
    argv = ["--curves", f"dyna={runs[0]},mono={runs[1]}", "--curves", f"dyna={runs[0]}"]
    argv += ["--curves", f"none={tmp_path}", "--output", str(tmp_path)]
    assert FIG.main(argv) == 0
    image = cv2.imread(str(tmp_path / "validation_curves.png"))[..., ::-1]
    w = FIG.CHART_SIZE[1]
    assert image.shape[:2] == (FIG.CHART_SIZE[0], 3 * w + 2 * 12)
    first, second = image[:, :w], image[:, w + 12 : 2 * w + 12]

    def has(img: np.ndarray, colour: tuple[int, int, int]) -> bool:
        return bool((img == np.array(colour, np.uint8)).all(axis=-1).any())

    assert has(first, PALETTE[0]) and has(first, PALETTE[1])
    assert has(second, PALETTE[0]) and not has(second, PALETTE[1])
    for bad in ("a", "=x", "a="):
        with pytest.raises(SystemExit):
            FIG.parse_args(["--curves", bad, "--output", "c"])
