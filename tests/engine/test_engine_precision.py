"""Precision, memory format and compilation in the training loop; older checkpoints still load."""

from __future__ import annotations

import csv
import dataclasses
import pathlib

import pytest
import torch

from dyna_geom.engine import (
    CheckpointError,
    Trainer,
    TrainerConfig,
    config_fingerprint,
    load_checkpoint,
    save_checkpoint,
)
from dyna_geom.engine.precision import (
    autocast_context,
    channels_last,
    float32_region,
    make_grad_scaler,
    native_bf16,
    resolve_precision,
    to_float32,
)

from .engine_toy import ToyConfig, ToyDataset, ToyTask


@pytest.fixture(autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _cfg(**kw) -> TrainerConfig:  # type: ignore[no-untyped-def]
    base = dict(epochs=2, batch_size=4, log_every=1, progress=False, tensorboard=False)
    base.update(kw)
    return TrainerConfig(**base)


def _rows(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


class Recording(ToyTask):
    """Records the autocast state and memory formats the hooks run with."""

    def __init__(self, **kw) -> None:  # type: ignore[no-untyped-def]
        super().__init__(**kw)
        self.seen_train: list[tuple[bool, torch.dtype, bool, bool]] = []
        self.seen_val: list[tuple[bool, bool]] = []

    def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
        cl = torch.channels_last
        self.seen_train.append(
            (
                torch.is_autocast_enabled("cpu"),
                torch.get_autocast_dtype("cpu"),
                batch["image"].is_contiguous(memory_format=cl),
                self.net[0].weight.is_contiguous(memory_format=cl),
            )
        )
        return super().training_step(batch, step_info)

    def validation_step(self, batch):  # type: ignore[no-untyped-def]
        cl = torch.channels_last
        self.seen_val.append(
            (torch.is_autocast_enabled("cpu"), batch["image"].is_contiguous(memory_format=cl))
        )
        return super().validation_step(batch)


def test_precision_is_validated() -> None:
    with pytest.raises(ValueError, match=r"train.precision must be one of '32', 'bf16'"):
        TrainerConfig(precision="fp8")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"train.precision='16-mixed' .* needs CUDA"):
        Trainer(ToyTask(), ToyDataset(16), None, _cfg(precision="16-mixed", device="cpu"))
    with pytest.raises(ValueError, match="needs CUDA"):
        make_grad_scaler("16-mixed", "cpu")
    assert make_grad_scaler("bf16", "cpu") is None


@pytest.mark.parametrize(
    "precision, fmt", [("32", False), ("bf16", False), ("bf16", True), ("32", True)]
)
def test_autocast_and_channels_last_in_training_and_validation(
    tmp_path: pathlib.Path, precision: str, fmt: bool
) -> None:
    torch.manual_seed(0)
    task = Recording()
    cfg = _cfg(epochs=1, precision=precision, channels_last=fmt)
    result = Trainer(task, ToyDataset(8), ToyDataset(4, seed=1), cfg, tmp_path).fit()
    assert result.step == 2 and result.nonfinite_skipped == 0
    bf16 = precision == "bf16"
    assert task.seen_train == [(bf16, torch.bfloat16, fmt, fmt)] * 2
    assert task.seen_val == [(bf16, fmt)]
    assert all(p.dtype == torch.float32 for p in task.parameters())  # weights stay float32
    assert (tmp_path / "pictures" / "step_0000002.png").is_file()  # make_picture under bf16


def test_bf16_resume_is_exact(tmp_path: pathlib.Path) -> None:
    """A bf16 + channels_last run that dies after step 6 and resumes equals an uninterrupted one."""
    cfg = ToyConfig(train=_cfg(epochs=3, precision="bf16", channels_last=True, ckpt_every_steps=4))

    class Boom(RuntimeError):
        pass

    class Dying(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            if step_info.step == 6:
                raise Boom("pre-empted")
            return super().training_step(batch, step_info)

    torch.manual_seed(0)
    ref = ToyTask()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    Trainer(
        ref, ToyDataset(16), ToyDataset(4, seed=1), cfg.train, tmp_path / "ref", config=cfg
    ).fit()
    run = tmp_path / "run"
    dying = Dying()
    dying.load_state_dict(init)
    with pytest.raises(Boom):
        Trainer(dying, ToyDataset(16), ToyDataset(4, seed=1), cfg.train, run, config=cfg).fit()
    resumed = ToyTask()
    resumed.load_state_dict(init)
    res = Trainer(resumed, ToyDataset(16), ToyDataset(4, seed=1), cfg.train, run, config=cfg).fit(
        resume="latest"
    )
    assert res.step == 12 and res.resumed_from is not None
    for a, b in zip(ref.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_checkpoint_without_the_new_fields_still_resumes(tmp_path: pathlib.Path) -> None:
    """A checkpoint whose config predates ``precision``/``channels_last``/``compile`` loads with
    their defaults; a changed value is still refused."""
    cfg = ToyConfig(train=_cfg(epochs=1))
    torch.manual_seed(0)
    Trainer(ToyTask(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy").fit()
    path = tmp_path / "checkpoints" / "latest.pt"
    state = load_checkpoint(path)
    for name in ("precision", "channels_last", "compile"):
        del state["config"]["train"][name]
    state["meta"]["config_fingerprint"] = config_fingerprint(state["config"])
    save_checkpoint(path, state)

    longer = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=2))
    result = Trainer(
        ToyTask(), ToyDataset(16), None, longer.train, tmp_path, config=longer, preset="toy"
    ).fit(resume="latest", allow_config_change=True)
    assert result.step == 8
    save_checkpoint(path, state)  # the old checkpoint again, now under the same config
    assert (
        Trainer(ToyTask(), ToyDataset(16), None, cfg.train, tmp_path, config=cfg, preset="toy")
        .fit(resume="latest")
        .step
        == 4
    )
    bf16 = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision="bf16"))
    with pytest.raises(CheckpointError, match=r"train.precision: '32' -> 'bf16'"):
        Trainer(
            ToyTask(), ToyDataset(16), None, bf16.train, tmp_path, config=bf16, preset="toy"
        ).fit(resume="latest")


def test_compile_keeps_state_dict_keys(tmp_path: pathlib.Path) -> None:
    torch.manual_seed(0)
    task = ToyTask()
    keys = list(task.state_dict())
    result = Trainer(task, ToyDataset(8), None, _cfg(epochs=1, compile=True), tmp_path).fit()
    assert result.step == 2 and result.nonfinite_skipped == 0
    assert list(task.state_dict()) == keys
    final = load_checkpoint(tmp_path / "final.pt")
    assert list(final["model"]) == keys
    assert task.net._compiled_call_impl is not None  # the Sequential was compiled in place


def test_tensor_terms_log_the_same_values_as_float_terms(tmp_path: pathlib.Path) -> None:
    class TensorTerms(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            loss, terms = super().training_step(batch, step_info)
            return loss, {"mse": loss.detach()}

    rows = []
    for k, cls in enumerate([ToyTask, TensorTerms]):
        torch.manual_seed(0)
        Trainer(
            cls(), ToyDataset(16), None, _cfg(log_every=3, grad_clip_norm=5.0), tmp_path / str(k)
        ).fit()
        rows.append(_rows(tmp_path / str(k) / "train.csv"))
    strip = [[{k: v for k, v in r.items() if k != "img_per_s"} for r in rs] for rs in rows]
    assert strip[0] == strip[1] and len(strip[0]) == 3
    assert {"loss", "mse", "grad_norm"} <= set(rows[1][0])

    class BadTerm(ToyTask):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            loss, _ = super().training_step(batch, step_info)
            return loss, {"map": batch["image"][:, 0]}

    with pytest.raises(TypeError, match=r"term 'map' must be a float or a 0-d tensor"):
        Trainer(BadTerm(), ToyDataset(16), None, _cfg(), tmp_path / "bad").fit()


# ------------------------------------------------------------------ the helpers
def test_float32_region_under_autocast() -> None:
    calls = []

    @float32_region
    def solve(A, rhs, *, extra):  # type: ignore[no-untyped-def]
        calls.append((A.dtype, rhs[0].dtype, extra["x"].dtype, torch.is_autocast_enabled("cpu")))
        return A @ rhs[0]

    A = torch.rand(3, 3)
    with autocast_context("bf16", "cpu"):
        low = A @ A
        out = solve(low, [low], extra={"x": torch.zeros(1, dtype=torch.float64)})
        assert low.dtype == torch.bfloat16 and out.dtype == torch.float32
        with float32_region():
            assert (A @ A).dtype == torch.float32
        assert (A @ A).dtype == torch.bfloat16  # restored after the block
    assert calls == [(torch.float32, torch.float32, torch.float64, False)]
    assert solve(A.double(), [A.double()], extra={"x": A}).dtype == torch.float64  # no autocast
    assert to_float32({"a": (low, 1)})["a"][0].dtype == torch.float32
    assert autocast_context("32", "cpu").__class__.__name__ == "nullcontext"


def test_channels_last_helper() -> None:
    x5 = torch.rand(2, 3, 4, 5, 6)  # (B, S, C, H, W)
    x4 = torch.rand(2, 4, 5, 6)
    out = channels_last({"image": x5, "K": torch.rand(2, 3, 3), "x": [x4], "m": x4 > 0.5})
    assert torch.equal(out["image"], x5) and torch.equal(out["x"][0], x4)
    assert out["x"][0].is_contiguous(memory_format=torch.channels_last)
    assert all(
        out["image"][:, i].is_contiguous(memory_format=torch.channels_last) for i in range(3)
    )
    assert out["K"].is_contiguous() and out["m"].is_contiguous()  # untouched


def test_grad_scaler_path_skips_overflow_and_is_checkpointed(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ``"16-mixed"`` step logic, run on CPU with a CPU ``GradScaler`` standing in: an
    overflowing scale makes the scaler skip steps (not counted as non-finite), its state goes
    into the checkpoint, and a resumed run continues exactly."""
    from dyna_geom.engine import trainer as trainer_module

    monkeypatch.setattr(
        trainer_module,
        "make_grad_scaler",
        lambda precision, device: torch.amp.GradScaler(
            "cpu", init_scale=2.0**127, growth_interval=2
        ),
    )

    class Spiky(ToyTask):  # a large loss in the first two steps: the scaled gradients overflow
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            loss, terms = super().training_step(batch, step_info)
            return (loss * 1e30 if step_info.step < 2 else loss), terms

    cfg = ToyConfig(train=_cfg(epochs=3, grad_clip_norm=1.0, ckpt_every_steps=4))
    torch.manual_seed(0)
    ref = Spiky()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    result = Trainer(ref, ToyDataset(16), None, cfg.train, tmp_path / "ref", config=cfg).fit()
    assert result.step == 12 and result.nonfinite_skipped == 0
    scales = [float(r["grad_scale"]) for r in _rows(tmp_path / "ref" / "train.csv")]
    assert scales[:3] == [2.0**126, 2.0**125, 2.0**125]  # halved after each overflow
    assert any(not torch.equal(init[k], v) for k, v in ref.state_dict().items())
    state = load_checkpoint(tmp_path / "ref" / "checkpoints" / "latest.pt")
    assert state["grad_scaler"]["scale"] == pytest.approx(scales[-1])

    class Boom(RuntimeError):
        pass

    class Dying(Spiky):
        def training_step(self, batch, step_info):  # type: ignore[no-untyped-def]
            if step_info.step == 6:
                raise Boom("pre-empted")
            return super().training_step(batch, step_info)

    run = tmp_path / "run"
    dying = Dying()
    dying.load_state_dict(init)
    with pytest.raises(Boom):
        Trainer(dying, ToyDataset(16), None, cfg.train, run, config=cfg).fit()
    resumed = Spiky()
    resumed.load_state_dict(init)
    Trainer(resumed, ToyDataset(16), None, cfg.train, run, config=cfg).fit(resume="latest")
    for a, b in zip(ref.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("native", [False, True])
def test_auto_precision_follows_the_hardware(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, native: bool
) -> None:
    """``"auto"`` trains in bf16 on a CPU with AVX512-BF16 or AMX and in float32 without (the
    CPU probes patched); the trainer's ``precision`` says which."""
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert native_bf16("cpu") is native
    assert resolve_precision("auto", "cpu") == ("bf16" if native else "32")
    assert resolve_precision("32", "cpu") == "32" and resolve_precision("bf16", "cpu") == "bf16"
    assert not native_bf16("meta")
    task = Recording()
    trainer = Trainer(task, ToyDataset(8), None, _cfg(epochs=1, precision="auto"), tmp_path)
    assert trainer.precision == ("bf16" if native else "32")
    trainer.fit()
    assert [enabled for enabled, *_ in task.seen_train] == [native] * 2
