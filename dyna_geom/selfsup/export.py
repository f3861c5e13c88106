"""The trained model as an ONNX graph, checked with onnxruntime: ``export``.

A sub-command of the recipes' shared command line (:mod:`dyna_geom.selfsup.cli`)::

    python recipes/<recipe>.py export --checkpoint RUN_DIR|final.pt --output model.onnx
        [--opset 18] [--exporter dynamo|legacy] [key=value ...]

Convention:
    - **ONNX graph** (:class:`InferenceGraph`): inputs ``image_tgt`` and ``image_prev``
      ``(1, 3, H, W)`` float32 RGB in [0, 1] at the network size, ``K`` ``(1, 3, 3)`` float32
      pixel intrinsics **at H x W** (scale them with the rule of :mod:`dyna_geom.selfsup.predict`:
      ``fx' = s fx``, ``cx' = (cx + 0.5) s - 0.5``); output ``depth`` ``(1, 1, H, W)``. The pose
      network runs inside. A single-frame model exports ``image_tgt`` only.
    - **Check.** The export is checked with onnxruntime against PyTorch on random and real
      (synthetic-scene) inputs; ``<output>.json`` documents the graph and the errors.
    - **Exporters.** The default exporter is ``torch.onnx.export(..., dynamo=True)`` at opset 18
      (its native opset); another opset, or a failure, falls back to the TorchScript exporter
      (opset 16+: ``grid_sample`` of the deformable attention). Batch size 1, static shapes.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from dyna_geom.data import SyntheticScenes
from dyna_geom.selfsup.predict import CameraModel, is_multi_frame
from dyna_geom.selfsup.task import SelfSupervisedDepthTask

__all__ = [
    "InferenceGraph",
    "export_onnx",
    "export_graph",
    "verify_export",
    "describe_export",
]


class InferenceGraph(nn.Module):
    """The exported inference graph: ``(image_tgt, image_prev, K) -> depth``.

    Args:
        task: a trained :class:`~dyna_geom.selfsup.task.SelfSupervisedDepthTask`.
        multi_frame: use ``image_prev`` as the source frame (offset ``-1``); ``False``: the
            graph takes ``image_tgt`` only (a single-frame model; ``K`` is then the default
            camera at the network size, unused by such networks).

    Shape:
        - image_tgt, image_prev: ``(B, 3, H, W)`` in [0, 1].
        - K: ``(B, 3, 3)`` pixel intrinsics at ``H x W``.
        - Output: ``(B, 1, H, W)`` depth.
    """

    def __init__(
        self, task: SelfSupervisedDepthTask, multi_frame: bool, network_hw: tuple[int, int]
    ) -> None:
        super().__init__()
        self.task = task
        self.multi_frame = multi_frame
        self.register_buffer(
            "default_K", CameraModel().at(network_hw, network_hw), persistent=False
        )

    def forward(
        self,
        image_tgt: torch.Tensor,
        image_prev: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if K is None:
            default_K: torch.Tensor = self.default_K  # type: ignore[assignment]
            K = default_K.expand(image_tgt.shape[0], 3, 3)
        if self.multi_frame:
            if image_prev is None:
                raise ValueError("image_prev is required by a multi-frame model")
            return self.task(image_tgt, [image_prev], K, offsets=[-1])
        return self.task(image_tgt, [], K)

    def extra_repr(self) -> str:
        return f"multi_frame={self.multi_frame}"


def _synthetic_pair(cfg: Any, network_hw: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    H, W = network_hw
    seed = int(getattr(getattr(cfg, "data", None), "seed", 0))
    item = SyntheticScenes("test", height=H, width=W, frame_ids=(0, -1), seed=seed, length=1)[0]
    return item["image"][0:1], item["image"][1:2], item["K"][None]


def export_onnx(
    task: SelfSupervisedDepthTask,
    cfg: Any,
    output: str,
    opset: int = 18,
    exporter: Literal["dynamo", "legacy"] = "dynamo",
    rtol: float = 1e-3,
    atol: float = 1e-5,
) -> dict[str, Any]:
    """Export the inference graph to ONNX, check it with onnxruntime against PyTorch and
    document it: :func:`export_graph`, :func:`verify_export`, :func:`describe_export`.

    Args:
        task: a trained task (moved to the CPU, eval mode).
        cfg: its recipe config (``cfg.data.height/width``; the synthetic seed for the real input).
        output: the ``.onnx`` path; ``<output>.json`` documents the model.
        opset: ONNX opset (16+: ``grid_sample``). The dynamo exporter's own opset is 18; if it
            cannot deliver the requested one the legacy (TorchScript) exporter is used.
        exporter: ``"dynamo"`` (``torch.onnx.export(..., dynamo=True)``) or ``"legacy"``.
        rtol, atol: the check passes if ``max |onnx - torch| <= atol + rtol * max |depth|`` on
            both inputs.

    Returns:
        The documentation dict (also written as JSON), with ``"passed"``.
    """
    if opset < 16:
        raise ValueError(
            f"--opset must be >= 16 (grid_sample of the deformable attention), got {opset}"
        )
    H, W = int(cfg.data.height), int(cfg.data.width)
    task = task.cpu().eval()
    graph = InferenceGraph(task, is_multi_frame(task), (H, W)).eval()
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(0)
    rand = (
        torch.rand(1, 3, H, W, generator=gen),
        torch.rand(1, 3, H, W, generator=gen),
        CameraModel().at((H, W), (H, W)),
    )
    inputs = {"random": rand, "real (synthetic scene)": _synthetic_pair(cfg, (H, W))}
    t0 = time.perf_counter()
    used, notes = export_graph(graph, rand, out, opset, exporter)
    export_s = time.perf_counter() - t0
    checks = verify_export(graph, out, inputs, rtol, atol)
    doc = describe_export(graph, out, used, (H, W), checks, rtol, atol)
    doc.update(export_seconds=export_s, notes=notes)
    out.with_name(out.name + ".json").write_text(json.dumps(doc, indent=2))
    return doc


def _input_names(graph: InferenceGraph) -> list[str]:
    return ["image_tgt", "image_prev", "K"] if graph.multi_frame else ["image_tgt"]


def _opset_of(model: Any) -> int:
    return max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))


def export_graph(
    graph: InferenceGraph,
    example: tuple[torch.Tensor, ...],
    out: Path,
    opset: int,
    exporter: Literal["dynamo", "legacy"] = "dynamo",
) -> tuple[str, list[str]]:
    """Write ``graph`` to ``out`` as ONNX with the dynamo exporter (falling back to the legacy
    one if it fails or gives another opset) or the legacy one. ``example``: ``(image_tgt,
    image_prev, K)``, of which a single-frame graph takes the first. Returns the exporter used
    and notes on any fallback."""
    import onnx

    names = _input_names(graph)
    args = example[: len(names)]
    large = sum(p.numel() * p.element_size() for p in graph.parameters()) > 1.5 * 2**30
    used, notes = exporter, []
    common: dict[str, Any] = {
        "input_names": names,
        "output_names": ["depth"],
        "opset_version": opset,
    }
    with warnings.catch_warnings():  # the exporters' tracer/deprecation chatter
        warnings.simplefilter("ignore")
        if exporter == "dynamo":
            try:
                torch.onnx.export(
                    graph, args, str(out), dynamo=True, external_data=large, verbose=False, **common
                )
                got = _opset_of(onnx.load(str(out), load_external_data=False))
                if got != opset:
                    notes.append(
                        f"dynamo exporter produced opset {got}, not {opset}: legacy exporter used"
                    )
                    used = "legacy"
            except Exception as err:  # noqa: BLE001 - fall back to the other exporter
                notes.append(
                    f"dynamo exporter failed ({type(err).__name__}: {str(err)[:200]}): legacy used"
                )
                used = "legacy"
        if used == "legacy":
            out.with_name(out.name + ".data").unlink(missing_ok=True)
            torch.onnx.export(
                graph, args, str(out), dynamo=False, do_constant_folding=True, **common
            )
    return used, notes


def verify_export(
    graph: InferenceGraph,
    out: Path,
    inputs: dict[str, tuple[torch.Tensor, ...]],
    rtol: float = 1e-3,
    atol: float = 1e-5,
) -> dict[str, dict[str, float]]:
    """Check the ONNX file ``out`` (``onnx.checker``) and run it with onnxruntime against
    ``graph`` on each labelled input: per label the max abs error, the max abs depth and
    ``passed`` (``max_abs_error <= atol + rtol * max_abs_depth`` and finite)."""
    import onnx
    import onnxruntime as ort

    onnx.checker.check_model(str(out))
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    names = _input_names(graph)
    checks: dict[str, dict[str, float]] = {}
    for label, tensors in inputs.items():
        feed = dict(zip(names, (t.numpy() for t in tensors)))
        with torch.no_grad():
            ref = graph(*tensors[: len(names)]).numpy()
        got = session.run(["depth"], feed)[0]
        max_err = float(np.abs(got - ref).max())
        scale = float(np.abs(ref).max())
        ok = bool(np.isfinite(got).all()) and max_err <= atol + rtol * scale
        checks[label] = {"max_abs_error": max_err, "max_abs_depth": scale, "passed": ok}
    return checks


def describe_export(
    graph: InferenceGraph,
    out: Path,
    exporter: str,
    network_hw: tuple[int, int],
    checks: dict[str, dict[str, float]],
    rtol: float = 1e-3,
    atol: float = 1e-5,
) -> dict[str, Any]:
    """The documentation of an exported graph: inputs, output, expected intrinsics, the
    verification of :func:`verify_export` and ``passed``, versions."""
    import onnx
    import onnxruntime as ort

    H, W = network_hw
    multi = graph.multi_frame
    described = {
        "image_tgt": f"(1, 3, {H}, {W}) float32 RGB in [0, 1], the target frame at the network size",
        "image_prev": f"(1, 3, {H}, {W}) float32 RGB in [0, 1], the previous frame (source, "
        "offset -1); for the first frame of a sequence pass image_tgt again",
        "K": f"(1, 3, 3) float32 pixel intrinsics at {H} x {W}, integer pixel centres "
        "(resize rule: fx' = s fx, cx' = (cx + 0.5) s - 0.5)",
    }
    depth = (
        f"(1, 1, {H}, {W}) float32 depth, the model's units (self-supervised: up to scale; "
        "median-scale for metric use)"
    )
    return {
        "model": out.name,
        "exporter": exporter,
        "opset": _opset_of(onnx.load(str(out))),
        "inputs": [{"name": n, "description": described[n]} for n in _input_names(graph)],
        "outputs": [{"name": "depth", "description": depth}],
        "network_size": [H, W],
        "multi_frame": multi,
        "pose_network_inside": multi,
        "expected_intrinsics": "pixel K at the network size; default camera fx=0.58 W, "
        "fy=1.92 H, cx=(W-1)/2, cy=(H-1)/2 (the synthetic scenes / KITTI-like)",
        "default_K": CameraModel().at((H, W), (H, W))[0].tolist(),
        "verification": {"tolerance": f"max abs error <= {atol} + {rtol} * max |depth|", **checks},
        "passed": all(bool(c["passed"]) for c in checks.values()),
        "versions": {
            "torch": str(torch.__version__),
            "onnx": onnx.__version__,
            "onnxruntime": ort.__version__,
        },
    }
