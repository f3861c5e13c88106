"""``predict`` and ``export`` of the recipes' command line on models trained with the smoke preset.

Dyna-DepthFormer (multi-frame: the previous frame is the source) and the Monodepth2 baseline
(single-frame) are each trained once for this module (3 steps on 64x96 synthetic scenes).
Inputs are synthetic-scene frames written as PNG at 128x160 (not the network size, so the
resize and the intrinsics scaling are exercised) and a 5-frame 64x96 mp4v video.

Reference for the predicted depth: the task's own inference graph ``task(image_tgt, [image_prev],
K_net, offsets=[-1])`` on the image resized with OpenCV (``INTER_AREA``), resized back
bilinearly (``align_corners=False``); tolerance 1e-5 absolute (float32, same operations).
ONNX parity: onnxruntime against PyTorch on a real synthetic pair, max abs error <= 1e-5 +
1e-3 * max |depth| (measured: 4.5e-8 on the smoke model's depths of about 0.2; 6.7e-6 on the
perturbed model's depths of about 2.8, both exporters).
"""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import load_recipe

from dyna_geom.data import SyntheticScenes
from dyna_geom.selfsup.cli import load_task
from dyna_geom.selfsup.predict import CameraModel, is_multi_frame, parse_intrinsics

ROOT = Path(__file__).resolve().parents[2]
NET_HW = (64, 96)  # the smoke preset's network size
IMG_HW = (128, 160)  # the test images' size


DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")


def _cli(mod: ModuleType, *args: str) -> int:
    return int(mod.main(mod.SPEC, list(args)))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for name, mod in (("dyna", DYNA), ("mono", MONO)):
        run = tmp_path_factory.mktemp(f"run_{name}")
        assert _cli(mod, "train", "--preset", "smoke", "--no-eval", "--run-dir", str(run)) == 0
        out[name] = run
    return out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A folder of 3 PNG frames of one clip (128x160), and a 5-frame 64x96 mp4v video."""
    base = tmp_path_factory.mktemp("inputs")
    clip = SyntheticScenes("test", height=IMG_HW[0], width=IMG_HW[1], frame_ids=(0, -1, -2),
                           length=1, seed=3)[0]["image"]  # fmt: skip
    folder = base / "seq"
    folder.mkdir()
    for i, frame in enumerate(clip.flip(0)):  # oldest first: t-2, t-1, t
        rgb = (frame.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(folder / f"frame_{i:02d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    video = base / "clip.mp4"
    frames = SyntheticScenes("test", height=64, width=96, frame_ids=(0, -1, -2), length=2,
                             seed=4)  # fmt: skip
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (96, 64))  # type: ignore[attr-defined]
    assert writer.isOpened()
    for i in range(5):
        rgb = (frames[i // 3]["image"][i % 3].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    empty = base / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    bad_video = base / "broken.mp4"
    bad_video.write_bytes(b"this is not a video" * 10)
    return {"folder": folder, "video": video, "empty": empty, "bad_video": bad_video,
            "image": folder / "frame_02.png"}  # fmt: skip


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path))
    assert bgr is not None, path
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _net(rgb: np.ndarray) -> torch.Tensor:
    small = cv2.resize(rgb, (NET_HW[1], NET_HW[0]), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small).permute(2, 0, 1).float()[None] / 255.0


def _reference(task: Any, rgb: np.ndarray, rgb_prev: np.ndarray | None) -> np.ndarray:
    """The inference graph at the network size (default camera), resized back."""
    K = CameraModel().at(rgb.shape[:2], NET_HW)
    x = _net(rgb)
    with torch.no_grad():
        if rgb_prev is None:
            depth = task(x, [], K)
        else:
            depth = task(x, [_net(rgb_prev)], K, offsets=[-1])
    full = F.interpolate(depth, size=rgb.shape[:2], mode="bilinear", align_corners=False)
    return full[0, 0].numpy()


def _check_depth_files(out: Path, name: str, hw: tuple[int, int]) -> np.ndarray:
    depth = np.load(out / f"{name}.npy")
    assert depth.dtype == np.float32 and depth.shape == hw
    assert np.isfinite(depth).all() and (depth > 0).all()
    png = cv2.imread(str(out / f"{name}.png"))
    assert png is not None and png.shape == (*hw, 3)
    return depth


# ---------------------------------------------------------------------------- predict
@pytest.mark.slow
def test_predict_one_image_is_its_own_previous_frame(runs, inputs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "one"
    assert _cli(DYNA, "predict", "--checkpoint", str(runs["dyna"]), "--input", str(inputs["image"]),
                "--output", str(out), "--no-progress") == 0  # fmt: skip
    depth = _check_depth_files(out, "frame_02", IMG_HW)
    task, cfg = load_task(DYNA.SPEC, str(runs["dyna"]))
    assert is_multi_frame(task) and (cfg.data.height, cfg.data.width) == NET_HW
    rgb = _read_rgb(inputs["image"])
    np.testing.assert_allclose(depth, _reference(task, rgb, rgb), rtol=0, atol=1e-5)
    record = json.loads((out / "predict.json").read_text())
    assert record["kind"] == "image" and record["frames"] == ["frame_02"]
    assert record["network_size"] == list(NET_HW) and record["multi_frame"] is True

    # the same camera given as pixel K at 128x160 (fx,fy,cx,cy or a .npy 3x3) or normalised:
    # scale_intrinsics is exact, so every form gives the default camera's depth
    fx, fy = 0.58 * IMG_HW[1], 1.92 * IMG_HW[0]
    cx, cy = (IMG_HW[1] - 1) / 2, (IMG_HW[0] - 1) / 2
    k_file = tmp_path / "K.npy"
    np.save(k_file, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))
    for i, option in enumerate([f"--intrinsics={fx},{fy},{cx},{cy}", f"--intrinsics={k_file}",
                                "--normalized-intrinsics=0.58,1.92,0.5,0.5"]):  # fmt: skip
        out_k = tmp_path / f"k{i}"
        assert _cli(DYNA, "predict", "--checkpoint", str(runs["dyna"]), "--input",
                    str(inputs["image"]), "--output", str(out_k), option, "--no-progress") == 0  # fmt: skip
        np.testing.assert_allclose(np.load(out_k / "frame_02.npy"), depth, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_predict_folder_is_a_sequence_batched(runs, inputs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    names = ["frame_00", "frame_01", "frame_02"]
    outs = {}
    for batch in ("2", "1"):  # 2: one batch of 2 and one of 1
        outs[batch] = tmp_path / f"b{batch}"
        assert _cli(DYNA, "predict", "--checkpoint", str(runs["dyna"]), "--input",
                    str(inputs["folder"]), "--output", str(outs[batch]), "--batch-size", batch,
                    "--no-progress") == 0  # fmt: skip
    depths = [_check_depth_files(outs["2"], n, IMG_HW) for n in names]
    for n, d in zip(names, depths):  # batched == one at a time
        np.testing.assert_allclose(np.load(outs["1"] / f"{n}.npy"), d, rtol=0, atol=1e-5)
    task, _ = load_task(DYNA.SPEC, str(runs["dyna"]))
    rgbs = [_read_rgb(inputs["folder"] / f"{n}.png") for n in names]
    # sorted by name; frame i's source is frame i-1; frame 0 repeats itself (default policy)
    np.testing.assert_allclose(depths[0], _reference(task, rgbs[0], rgbs[0]), rtol=0, atol=1e-5)
    np.testing.assert_allclose(depths[2], _reference(task, rgbs[2], rgbs[1]), rtol=0, atol=1e-5)
    # (after 3 smoke steps the source's influence on depth is below 1e-7: the attention's
    # output projection starts at zero; the source is tested with a recording model below)

    # --first-frame skip: no output for frame 0, the others unchanged
    skip = tmp_path / "skip"
    assert _cli(DYNA, "predict", "--checkpoint", str(runs["dyna"]), "--input",
                str(inputs["folder"]), "--output", str(skip), "--first-frame", "skip",
                "--no-progress") == 0  # fmt: skip
    assert not (skip / "frame_00.npy").exists() and not (skip / "frame_00.png").exists()
    for n, d in zip(names[1:], depths[1:]):
        np.testing.assert_allclose(np.load(skip / f"{n}.npy"), d, rtol=0, atol=1e-5)
    assert json.loads((skip / "predict.json").read_text())["skipped"] == ["frame_00"]


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["repeat", "skip"])
def test_predict_video_streams_frames_and_writes_mp4(runs, inputs, tmp_path, policy) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / policy
    assert _cli(DYNA, "predict", "--checkpoint", str(runs["dyna"]), "--input", str(inputs["video"]),
                "--output", str(out), "--first-frame", policy, "--batch-size", "3",
                "--no-progress") == 0  # fmt: skip
    first = 0 if policy == "repeat" else 1
    names = [f"clip_{i:06d}" for i in range(first, 5)]
    for name in names:
        _check_depth_files(out, name, (64, 96))
    assert not (out / "clip_000000.npy").exists() or policy == "repeat"
    assert sorted(p.stem for p in out.glob("*.npy")) == names
    cap = cv2.VideoCapture(str(out / "clip_depth.mp4"))
    assert cap.isOpened()
    count = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (64, 2 * 96, 3)  # input | depth side by side
        count += 1
    cap.release()
    assert count == len(names)
    # frame 1's source is the decoded frame 0 (checked against the graph on the decoded frames)
    cap = cv2.VideoCapture(str(inputs["video"]))
    decoded = [cv2.cvtColor(cap.read()[1], cv2.COLOR_BGR2RGB) for _ in range(2)]
    cap.release()
    task, _ = load_task(DYNA.SPEC, str(runs["dyna"]))
    K = CameraModel().at((64, 96), NET_HW)
    x0, x1 = (torch.from_numpy(f).permute(2, 0, 1).float()[None] / 255.0 for f in decoded)
    with torch.no_grad():
        ref = task(x1, [x0], K, offsets=[-1])[0, 0].numpy()
    np.testing.assert_allclose(np.load(out / "clip_000001.npy"), ref, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_predict_single_frame_model_uses_no_source(runs, inputs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    task, _ = load_task(MONO.SPEC, str(runs["mono"]))
    assert not is_multi_frame(task)
    out = tmp_path / "mono"
    # the first-frame policy is moot for a single-frame model: every frame is predicted
    assert _cli(MONO, "predict", "--checkpoint", str(runs["mono"]), "--input", str(inputs["folder"]),
                "--output", str(out), "--first-frame", "skip", "--no-progress") == 0  # fmt: skip
    for name in ("frame_00", "frame_01", "frame_02"):
        depth = _check_depth_files(out, name, IMG_HW)
        rgb = _read_rgb(inputs["folder"] / f"{name}.png")
        np.testing.assert_allclose(depth, _reference(task, rgb, None), rtol=0, atol=1e-5)


class _Recorder(torch.nn.Module):
    """A stand-in task that records its inputs; depth = 1 + the source's mean intensity (or
    2 - the target's for a single-frame model), so the output shows which source was used."""

    def __init__(self, test_frame_ids: tuple[int, ...]) -> None:
        super().__init__()
        self.test_frame_ids = test_frame_ids
        self.depth_net = SimpleNamespace(
            uses_sources=len(test_frame_ids) > 1
        )  # the protocol's flag
        self.calls: list[tuple[torch.Tensor, list[torch.Tensor], torch.Tensor, Any]] = []

    def forward(self, image_tgt, images_src, K, offsets=None):  # type: ignore[no-untyped-def]
        self.calls.append((image_tgt.clone(), [s.clone() for s in images_src], K.clone(), offsets))
        if images_src:
            return 1.0 + images_src[0].mean(1, keepdim=True)
        return 2.0 - image_tgt.mean(1, keepdim=True)


@pytest.mark.parametrize("policy", ["repeat", "skip"])
def test_predict_previous_frame_is_the_source(inputs, tmp_path, policy) -> None:  # type: ignore[no-untyped-def]
    from dyna_geom.selfsup.predict import predict

    names = ["frame_00", "frame_01", "frame_02"]
    rgbs = [_read_rgb(inputs["folder"] / f"{n}.png") for n in names]
    rec = _Recorder((0, -1))
    summary = predict(rec, NET_HW, str(inputs["folder"]), str(tmp_path), batch_size=2,
                      first_frame=policy, progress=False)  # fmt: skip
    first = 0 if policy == "repeat" else 1
    assert summary.names == names[first:] and summary.skipped == names[:first]
    assert [len(c[0]) for c in rec.calls] == ([2, 1] if policy == "repeat" else [2])  # batches
    tgt = torch.cat([c[0] for c in rec.calls])
    src = torch.cat([c[1][0] for c in rec.calls])
    K = torch.cat([c[2] for c in rec.calls])
    assert all(c[3] == [-1] for c in rec.calls)  # the source is the previous frame
    for j, i in enumerate(range(first, 3)):
        torch.testing.assert_close(tgt[j : j + 1], _net(rgbs[i]), rtol=0, atol=0)
        torch.testing.assert_close(src[j : j + 1], _net(rgbs[max(i - 1, 0)]), rtol=0, atol=0)
        torch.testing.assert_close(K[j : j + 1], CameraModel().at(IMG_HW, NET_HW))
        expected = F.interpolate(1.0 + _net(rgbs[max(i - 1, 0)]).mean(1, keepdim=True),
                                 size=IMG_HW, mode="bilinear", align_corners=False)  # fmt: skip
        np.testing.assert_allclose(np.load(tmp_path / f"{names[i]}.npy"), expected[0, 0],
                                   rtol=0, atol=1e-6)  # fmt: skip

    # a single-frame model gets no source; every frame is predicted whatever the policy
    mono = _Recorder((0,))
    summary = predict(mono, NET_HW, str(inputs["folder"]), str(tmp_path / "mono"), batch_size=4,
                      first_frame=policy, progress=False)  # fmt: skip
    assert summary.names == names and not summary.skipped and not summary.multi_frame
    assert len(mono.calls) == 1 and mono.calls[0][1] == []


def test_predict_video_source_is_previous_decoded_frame(inputs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from dyna_geom.selfsup.predict import predict

    cap = cv2.VideoCapture(str(inputs["video"]))
    decoded = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        decoded.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    assert len(decoded) == 5
    rec = _Recorder((0, -1))
    summary = predict(rec, NET_HW, str(inputs["video"]), str(tmp_path), batch_size=2,
                      progress=False)  # fmt: skip
    assert summary.names == [f"clip_{i:06d}" for i in range(5)]
    assert [len(c[0]) for c in rec.calls] == [2, 2, 1]  # streamed in batches of 2
    src = torch.cat([c[1][0] for c in rec.calls])
    for i in range(5):
        torch.testing.assert_close(src[i : i + 1], _net(decoded[max(i - 1, 0)]), rtol=0, atol=0)


# ---------------------------------------------------------------------------- export
def _onnx_parity(model: Path, task: Any, multi: bool) -> float:
    import onnxruntime as ort

    item = SyntheticScenes("test", height=NET_HW[0], width=NET_HW[1], frame_ids=(0, -1), length=2,
                           seed=9)[1]  # fmt: skip
    tgt, prev, K = item["image"][0:1], item["image"][1:2], item["K"][None]
    session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    feed = {"image_tgt": tgt.numpy()}
    if multi:
        feed.update(image_prev=prev.numpy(), K=K.numpy())
    assert sorted(i.name for i in session.get_inputs()) == sorted(feed)
    got = session.run(["depth"], feed)[0]
    with torch.no_grad():
        ref = (task(tgt, [prev], K, offsets=[-1]) if multi else task(tgt, [], K)).numpy()
    assert got.shape == ref.shape == (1, 1, *NET_HW)
    err = float(np.abs(got - ref).max())
    assert err <= 1e-5 + 1e-3 * float(np.abs(ref).max()), err
    return err


@pytest.mark.slow
def test_export_onnx_matches_pytorch(runs, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    model = tmp_path / "onnx" / "dyna.onnx"
    assert _cli(DYNA, "export", "--checkpoint", str(runs["dyna"]), "--output", str(model)) == 0
    printed = capsys.readouterr().out
    assert "max abs error" in printed and "FAILED" not in printed
    doc = json.loads(model.with_name("dyna.onnx.json").read_text())
    assert [i["name"] for i in doc["inputs"]] == ["image_tgt", "image_prev", "K"]
    assert [o["name"] for o in doc["outputs"]] == ["depth"]
    assert doc["opset"] >= 16 and doc["passed"] and doc["pose_network_inside"]
    assert doc["network_size"] == list(NET_HW)
    for label in ("random", "real (synthetic scene)"):
        check = doc["verification"][label]
        assert check["passed"] and check["max_abs_error"] <= 1e-5 + 1e-3 * check["max_abs_depth"]
    np.testing.assert_allclose(doc["default_K"], CameraModel().at(NET_HW, NET_HW)[0], atol=1e-6)
    task, _ = load_task(DYNA.SPEC, str(runs["dyna"]))
    _onnx_parity(model, task, multi=True)


@pytest.mark.slow
def test_export_graph_uses_the_previous_frame(runs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The exported pose + cross-attention path responds to ``image_prev`` exactly as PyTorch.

    After 3 smoke steps the attention's zero-initialised output projection keeps the source's
    influence below 1e-7, so the weights are perturbed first (projection ~ N(0, 1), finest
    disparity head ~ N(0, 0.3) with bias -3): depths of about 2.2-2.6 whose change with the
    source (about 7e-4) is far above the export error.
    """
    import onnxruntime as ort

    from dyna_geom.selfsup.export import export_onnx

    task, cfg = load_task(DYNA.SPEC, str(runs["dyna"]))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        task.depth_net.proj_out.weight.normal_(0, 1.0, generator=g)
        head = dict(task.depth_net.decoder.named_parameters())
        head["disp_convs.0.1.weight"].normal_(0, 0.3, generator=g)
        head["disp_convs.0.1.bias"].sub_(3.0)
    model = tmp_path / "perturbed.onnx"
    doc = export_onnx(task, cfg, str(model))
    assert doc["passed"], doc["verification"]
    item = SyntheticScenes("test", height=NET_HW[0], width=NET_HW[1], frame_ids=(0, -1), length=2,
                           seed=9)[1]  # fmt: skip
    tgt, prev, K = item["image"][0:1], item["image"][1:2], item["K"][None]
    session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    outs, refs = [], []
    for source in (prev, tgt):  # the true previous frame, and the target repeated
        outs.append(session.run(["depth"], {"image_tgt": tgt.numpy(), "image_prev": source.numpy(),
                                            "K": K.numpy()})[0])  # fmt: skip
        with torch.no_grad():
            refs.append(task(tgt, [source], K, offsets=[-1]).numpy())
    assert float(refs[0].std()) > 1e-2  # a depth map with structure, not a constant
    change = np.abs(refs[0] - refs[1]).max()
    assert change > 1e-4  # the source frame matters ...
    for out, ref in zip(outs, refs):  # ... and the ONNX graph follows it
        assert np.abs(out - ref).max() <= 1e-5 + 1e-3 * np.abs(ref).max()
    np.testing.assert_allclose(outs[0] - outs[1], refs[0] - refs[1], rtol=0, atol=0.05 * change)


@pytest.mark.slow
def test_export_single_frame_legacy_exporter(runs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = tmp_path / "mono.onnx"
    assert _cli(MONO, "export", "--checkpoint", str(runs["mono"]), "--output", str(model),
                "--exporter", "legacy", "--opset", "17") == 0  # fmt: skip
    doc = json.loads(model.with_name("mono.onnx.json").read_text())
    assert [i["name"] for i in doc["inputs"]] == ["image_tgt"] and doc["opset"] == 17
    assert doc["exporter"] == "legacy" and not doc["multi_frame"]
    task, _ = load_task(MONO.SPEC, str(runs["mono"]))
    _onnx_parity(model, task, multi=False)


# ---------------------------------------------------------------------------- bad input
def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.mark.slow
def test_bad_input_is_one_line_error(runs, inputs, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    ckpt, out = str(runs["dyna"]), str(tmp_path / "out")
    predict = ["predict", "--checkpoint", ckpt, "--output", out, "--no-progress"]
    k34 = tmp_path / "K34.npy"
    np.save(k34, np.eye(3, 4))
    cases = [
        (["predict", "--checkpoint", str(tmp_path / "nope"), "--input", str(inputs["image"]),
          "--output", out], "checkpoint not found"),
        (["export", "--checkpoint", str(tmp_path / "nope.pt"), "--output", str(tmp_path / "m.onnx")],
         "checkpoint not found"),
        ([*predict, "--input", str(inputs["bad_video"])], "cannot be opened"),
        ([*predict, "--input", str(inputs["empty"])], "is empty: no images"),
        ([*predict, "--input", str(tmp_path / "missing.png")], "--input not found"),
        ([*predict, "--input", str(inputs["image"]), "--intrinsics=100,100,47.5"],
         "--intrinsics must have shape (4,)"),
        ([*predict, "--input", str(inputs["image"]), f"--intrinsics={k34}"],
         "must hold a 3x3 matrix, got shape (3, 4)"),
        ([*predict, "--input", str(inputs["image"]), "--intrinsics=-5,100,47.5,31.5"],
         "--intrinsics: focal lengths must be positive"),
        ([*predict, "--input", str(inputs["image"]), "--normalized-intrinsics=0.58,0,0.5,0.5"],
         "--normalized-intrinsics: focal lengths must be positive"),
        ([*predict, "--input", str(inputs["image"]), "--first-frame", "skip"],
         "nothing to predict"),
    ]  # fmt: skip
    for argv, expected in cases:
        assert _cli(DYNA, *argv) == 2, argv
        line = _error_line(capsys)
        assert expected in line, (argv, line)
    assert not (tmp_path / "out").exists()  # nothing written by a refused command


def test_parse_intrinsics_validation(tmp_path: Path) -> None:
    K = parse_intrinsics("100, 110, 47.5, 31.5")
    np.testing.assert_array_equal(K, [[100, 0, 47.5], [0, 110, 31.5], [0, 0, 1]])
    txt = tmp_path / "K.txt"
    np.savetxt(txt, K)
    np.testing.assert_array_equal(parse_intrinsics(str(txt)), K)
    bad_row = tmp_path / "bad.txt"
    np.savetxt(bad_row, np.array([[100, 0, 47.5], [0, 110, 31.5], [0, 1, 1]]))
    with pytest.raises(ValueError, match="last row"):
        parse_intrinsics(str(bad_row))
    with pytest.raises(ValueError, match="finite"):
        parse_intrinsics("nan,100,47.5,31.5")
    with pytest.raises(ValueError, match="comma-separated numbers"):
        parse_intrinsics("fx,fy,cx,cy")
    with pytest.raises(FileNotFoundError, match="--intrinsics file not found"):
        parse_intrinsics(str(tmp_path / "missing.txt"))
    # the default camera at the network size is the synthetic scenes' K
    item = SyntheticScenes("test", height=64, width=96, frame_ids=(0, -1), length=1)[0]
    torch.testing.assert_close(CameraModel().at((64, 96), (64, 96))[0], item["K"])
