"""dyna_geom.DepthPredictor: a trained model on one's own frames from Python (numpy or torch,
any size), its streaming form, its errors, and the command line built on it."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import load_recipe
from skimage.data import astronaut, chelsea

import dyna_geom
from dyna_geom.engine.checkpoint import save_checkpoint
from dyna_geom.engine.config import to_dict
from dyna_geom.geometry import intrinsics_from_normalized
from dyna_geom.models import DynaDepthNet, SingleFrameDepthNet
from dyna_geom.selfsup.camera import CameraModel
from dyna_geom.selfsup.predictor import DepthPredictor

ROOT = Path(__file__).resolve().parents[2]
MONO = load_recipe("monodepth2")


@pytest.fixture(scope="module")
def dyna_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The old-checkpoint fixture: a Dyna-DepthFormer smoke model (64x96)."""
    path = tmp_path_factory.mktemp("predictor") / "final.pt"
    with gzip.open(ROOT / "tests/data/old_checkpoint/dyna_depthformer_smoke.pt.gz") as src:
        with path.open("wb") as dst:
            shutil.copyfileobj(src, dst)
    return path


@pytest.fixture(scope="module")
def predictor(dyna_file: Path) -> DepthPredictor:
    return DepthPredictor.from_checkpoint(dyna_file, device="cpu")


def _pair() -> tuple[np.ndarray, np.ndarray]:
    """A real photograph and the same scene a few pixels on (a camera moving sideways)."""
    image = astronaut()
    return image, np.ascontiguousarray(np.roll(image, 4, axis=1))


def test_top_level_name() -> None:
    assert dyna_geom.DepthPredictor is DepthPredictor
    with pytest.raises(AttributeError):
        _ = dyna_geom.NoSuchName  # type: ignore[attr-defined]


def test_one_photograph_gives_a_finite_positive_depth_of_its_size(predictor) -> None:
    assert type(predictor.task.depth_net) is DynaDepthNet and predictor.network_hw == (64, 96)
    image = astronaut()
    out = predictor.predict([image])
    assert isinstance(out.depth, np.ndarray) and out.depth.dtype == np.float32
    assert out.depth.shape == image.shape[:2] and out.pose is None
    assert np.isfinite(out.depth).all() and (out.depth > 0).all()


def test_a_pair_gives_a_depth_of_its_size_and_a_pose(predictor) -> None:
    prev, cur = _pair()
    out = predictor.predict([prev, cur])
    assert out.depth.shape == cur.shape[:2] and np.isfinite(out.depth).all()
    assert (out.depth > 0).all()
    assert isinstance(out.pose, np.ndarray) and out.pose.shape == (4, 4)
    np.testing.assert_allclose(out.pose[3], [0, 0, 0, 1])
    single = predictor.predict([cur]).depth
    assert not np.array_equal(single, out.depth)  # the multi-frame network read the previous frame


def test_any_size_and_the_default_camera_scale_exactly(predictor) -> None:
    image = chelsea()  # 300 x 451: neither side a multiple of 32, another aspect ratio
    h, w = image.shape[:2]
    K = intrinsics_from_normalized(torch.as_tensor(CameraModel().normalized_K), h, w)
    a, b = predictor.predict([image]), predictor.predict([image], K=K[0].numpy())
    assert a.depth.shape == (h, w)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-5, atol=1e-4)  # the default K = its pixel form
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-4)


def test_torch_frames_give_torch_and_match_numpy_at_the_network_size(predictor) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 96, 3), dtype=np.uint8) for _ in range(2)]
    as_torch = [torch.from_numpy(f).permute(2, 0, 1).float() / 255 for f in frames]
    a, b = predictor.predict(frames), predictor.predict(as_torch)
    assert isinstance(b.depth, torch.Tensor) and b.depth.shape == (64, 96)
    np.testing.assert_allclose(b.depth.numpy(), a.depth, rtol=1e-5)
    np.testing.assert_allclose(b.pose.numpy(), a.pose, rtol=1e-4, atol=1e-6)


def test_the_stream_keeps_the_previous_frame(predictor) -> None:
    prev, cur = _pair()
    stream = predictor.stream()
    first, second = stream.push(prev), stream.push(cur)
    assert first.pose is None and second.pose is not None
    np.testing.assert_array_equal(second.depth, predictor.predict([prev, cur]).depth)
    np.testing.assert_array_equal(first.depth, predictor.predict([prev]).depth)
    stream.reset()
    assert stream.push(cur).pose is None


@pytest.mark.parametrize(
    ("frames", "error", "match"),
    [
        ([np.zeros((8, 8, 3))], TypeError, r"frames\[0\].*uint8.*float64"),
        ([np.zeros((8, 8), np.uint8)], ValueError, r"frames\[0\].*\(H, W, 3\).*\(8, 8\)"),
        ([np.zeros((8, 8, 4), np.uint8)], ValueError, r"\(H, W, 3\)"),
        ([np.zeros((8, 8, 3), np.uint8), np.zeros((9, 8, 3), np.uint8)], ValueError, "one size"),
        ([np.zeros((8, 8, 3), np.uint8), torch.zeros(3, 8, 8)], TypeError, "all be numpy"),
        ([torch.zeros(8, 8, 3)], ValueError, r"\(3, H, W\)"),
        ([torch.zeros(3, 8, 8, dtype=torch.int64)], TypeError, "float or uint8"),
        ([], ValueError, "1 or 2 frames"),
        ([np.zeros((8, 8, 3), np.uint8)] * 3, ValueError, "1 or 2 frames"),
        (np.zeros((8, 8, 3), np.uint8), TypeError, "list of frames"),
        (["frame.png"], TypeError, "all be numpy"),
    ],
)
def test_bad_frames_are_named(predictor, frames, error, match) -> None:
    with pytest.raises(error, match=match):
        predictor.predict(frames)


def test_a_bad_K_is_named(predictor) -> None:
    with pytest.raises(ValueError, match="K"):
        predictor.predict([astronaut()], K=np.eye(2))
    with pytest.raises(ValueError, match="focal"):
        predictor.predict([astronaut()], K=np.diag([-1.0, 1.0, 1.0]))


def test_the_baseline_loads_without_its_recipe_module(tmp_path: Path) -> None:
    cfg = MONO.smoke()
    torch.manual_seed(0)
    task = MONO.build_task(cfg)
    path = save_checkpoint(
        tmp_path / "final.pt", {"model": task.state_dict(), "config": to_dict(cfg), "step": 3}
    )
    predictor = DepthPredictor.from_checkpoint(tmp_path, device="cpu")  # a run folder
    assert type(predictor.task.depth_net) is SingleFrameDepthNet and not predictor.multi_frame
    assert predictor.task.step == 3
    prev, cur = _pair()
    out = predictor.predict([prev, cur])
    assert out.depth.shape == cur.shape[:2] and (out.depth > 0).all() and out.pose is not None
    np.testing.assert_array_equal(out.depth, predictor.predict([cur]).depth)  # single-frame
    with torch.no_grad():
        x = predictor.network_input(cur)[None]
        expected = task.eval()(x, [], predictor.network_K(cur.shape[:2]))
    small = predictor.depth_batch(x, None, predictor.network_K(cur.shape[:2]), [(64, 96)])[0]
    torch.testing.assert_close(small, expected[0, 0])
    assert path.is_file()


def test_not_a_model_file(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "x.pt", {"weights": {}})
    with pytest.raises(ValueError, match="not a dyna_geom model file"):
        DepthPredictor.from_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        DepthPredictor.from_checkpoint(tmp_path / "missing.pt")
