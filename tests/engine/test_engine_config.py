"""Config: YAML round trip, override coercion, one-line errors, presets, fingerprints."""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import pytest

from dyna_geom.engine import (
    ConfigError,
    PresetRegistry,
    TrainerConfig,
    apply_overrides,
    config_diff,
    config_fingerprint,
    from_dict,
    from_yaml,
    get_preset,
    list_presets,
    register_preset,
    to_dict,
    to_yaml,
    upgrade_dict,
)


@dataclass
class ModelCfg:
    num_points: int = 4
    num_heads: int = 8
    encoder: Literal["resnet18", "resnet50"] = "resnet50"
    dropout: float = 0.0
    use_motion: bool = True


@dataclass
class DataCfg:
    root: pathlib.Path | None = None
    frame_ids: tuple[int, ...] = (0, -1, 1)
    size: tuple[int, int] = (192, 640)
    splits: list[str] = field(default_factory=lambda: ["train", "val"])


@dataclass
class FullCfg:
    model: ModelCfg = field(default_factory=ModelCfg)
    data: DataCfg = field(default_factory=DataCfg)
    train: TrainerConfig = field(default_factory=TrainerConfig)
    weights: dict[str, float] = field(default_factory=lambda: {"photo": 1.0, "smooth": 1e-3})
    note: str = "paper"


def test_yaml_round_trip(tmp_path: pathlib.Path) -> None:
    cfg = apply_overrides(
        FullCfg(), ["data.root=/data/kitti", "model.encoder=resnet18", "train.max_steps=7"]
    )
    path = to_yaml(cfg, tmp_path / "run" / "config.yaml")
    text = path.read_text()
    assert "frame_ids: [0, -1, 1]" in text  # lists stay readable
    back = from_yaml(FullCfg, path)
    assert back == cfg
    assert isinstance(back.data.frame_ids, tuple) and isinstance(back.data.root, pathlib.Path)
    assert config_fingerprint(back) == config_fingerprint(cfg)


def test_overrides_coerce_to_annotations() -> None:
    base = FullCfg()
    cfg = apply_overrides(
        base,
        [
            "train.grad_clip_norm=1e-1",
            "model.num_points=2",
            "data.frame_ids=[0,-1]",
            "data.size=96,320",
            "model.use_motion=off",
            "train.max_steps=none",
            "train.scheduler_interval=step",
            "model.dropout=1e-4",
            "data.splits=[test]",
            "weights={photo: 2, smooth: 0.5}",
            "note='a=b'",
        ],
    )
    assert cfg.train.grad_clip_norm == pytest.approx(0.1)
    assert cfg.model.num_points == 2 and isinstance(cfg.model.num_points, int)
    assert cfg.data.frame_ids == (0, -1)
    assert cfg.data.size == (96, 320)
    assert cfg.model.use_motion is False
    assert cfg.train.max_steps is None
    assert cfg.train.scheduler_interval == "step"
    assert cfg.model.dropout == pytest.approx(1e-4) and isinstance(cfg.model.dropout, float)
    assert cfg.data.splits == ["test"]
    assert cfg.weights == {"photo": 2.0, "smooth": 0.5}
    assert cfg.note == "a=b"
    # the input is not mutated
    assert base == FullCfg()


@pytest.mark.parametrize(
    "flag,value", [("true", True), ("1", True), ("Yes", True), ("no", False), ("0", False)]
)
def test_bool_words(flag: str, value: bool) -> None:
    assert apply_overrides(FullCfg(), [f"model.use_motion={flag}"]).model.use_motion is value


def test_unknown_key_suggests_close_match() -> None:
    with pytest.raises(
        ConfigError,
        match=r"unknown config key 'model.num_pionts'; did you mean 'model.num_points'\?",
    ):
        apply_overrides(FullCfg(), ["model.num_pionts=2"])
    with pytest.raises(ConfigError, match="unknown config key 'modle.num_points'"):
        apply_overrides(FullCfg(), ["modle.num_points=2"])
    with pytest.raises(ConfigError, match="unknown config key 'data.nope'"):
        from_dict(FullCfg, {"data": {"nope": 1}})


@pytest.mark.parametrize(
    "override,match",
    [
        ("model.num_points=two", r"cannot set 'model.num_points' to 'two': expected int"),
        ("model.num_points=1.5", r"cannot set 'model.num_points'"),
        ("model.use_motion=maybe", r"cannot set 'model.use_motion' to 'maybe': expected bool"),
        ("model.encoder=vgg", r"cannot set 'model.encoder'.*choose from 'resnet18', 'resnet50'"),
        ("data.size=[1,2,3]", r"cannot set 'data.size'.*exactly 2 items"),
        ("train.epochs=none", r"cannot set 'train.epochs'"),
        ("model=3", r"cannot set 'model'"),
        ("noequals", r"must look like key=value"),
    ],
)
def test_uncoercible_value_is_one_line(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        apply_overrides(FullCfg(), [override])
    assert "\n" not in str(info.value)


def test_from_yaml_errors(tmp_path: pathlib.Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  num_heads: 8\n  num_point: 3\n")
    with pytest.raises(
        ConfigError, match=r"unknown config key 'model.num_point'; did you mean 'model.num_points'"
    ):
        from_yaml(FullCfg, bad)
    with pytest.raises(ConfigError, match="config file not found"):
        from_yaml(FullCfg, tmp_path / "missing.yaml")


def test_presets_and_unknown_preset() -> None:
    reg = PresetRegistry("t")

    @reg.register("smoke")
    def smoke() -> FullCfg:
        return FullCfg(note="smoke")

    @reg.register("paper")
    def paper() -> FullCfg:
        return FullCfg()

    assert reg.get("smoke").note == "smoke"
    assert reg.get("smoke") is not reg.get("smoke")  # fresh object each time
    with pytest.raises(ConfigError, match=r"unknown preset 'x'; choose from paper, smoke"):
        reg.get("x")

    register_preset("cpu", namespace="engine_cfg_test")(lambda: FullCfg(note="cpu"))
    assert get_preset("cpu", namespace="engine_cfg_test").note == "cpu"
    assert list_presets(namespace="engine_cfg_test") == ["cpu"]
    with pytest.raises(ConfigError, match="unknown preset 'gpu'; choose from cpu"):
        get_preset("gpu", namespace="engine_cfg_test")


def test_fingerprint_and_diff() -> None:
    a, b = FullCfg(), apply_overrides(FullCfg(), ["train.epochs=30"])
    assert config_fingerprint(a) != config_fingerprint(b)
    assert config_fingerprint(a) == config_fingerprint(to_dict(a))
    assert config_diff(a, b) == ["train.epochs: 1 -> 30"]


def test_trainer_config_validates() -> None:
    with pytest.raises(ValueError, match="train.batch_size must be >= 1"):
        TrainerConfig(batch_size=0)
    with pytest.raises(ValueError, match="train.grad_clip_norm"):
        TrainerConfig(grad_clip_norm=-1.0)


@dataclass
class OptimCfg:
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)


@dataclass
class GroupedCfg:
    """A section that grouped two of its flat keys and removed one."""

    MOVED_KEYS: ClassVar[dict[str, str]] = {"lr": "optim.lr", "beta_pair": "optim.betas"}
    REMOVED_KEYS: ClassVar[dict[str, tuple[Any, str]]] = {"knob": (False, "measured worse")}

    depth: float = 1.0
    optim: OptimCfg = field(default_factory=OptimCfg)


@dataclass
class RootCfg:
    task: GroupedCfg = field(default_factory=GroupedCfg)
    name: str = "run"


def test_a_moved_key_is_an_error_naming_its_new_place(tmp_path: pathlib.Path) -> None:
    with pytest.raises(ConfigError, match=r"^config key 'task.lr' moved to 'task.optim.lr'$"):
        apply_overrides(RootCfg(), ["task.lr=0.1"])
    with pytest.raises(ConfigError, match=r"^config key 'task.knob' was removed: measured worse$"):
        apply_overrides(RootCfg(), ["task.knob=true"])
    path = tmp_path / "c.yaml"
    path.write_text("task:\n  beta_pair: [0.5, 0.9]\n")
    with pytest.raises(
        ConfigError, match=r"^config key 'task.beta_pair' moved to 'task.optim.betas'$"
    ):
        from_yaml(RootCfg, path)
    assert apply_overrides(RootCfg(), ["task.optim.lr=0.1"]).task.optim.lr == 0.1


def test_upgrade_dict_moves_stored_keys_and_drops_removed_no_ops() -> None:
    stored = {
        "name": "old",
        "task": {"depth": 2.0, "lr": 0.1, "beta_pair": [0.5, 0.9], "knob": False},
    }
    up = upgrade_dict(RootCfg, stored)
    assert up == {"name": "old", "task": {"depth": 2.0, "optim": {"lr": 0.1, "betas": [0.5, 0.9]}}}
    assert stored["task"]["lr"] == 0.1  # the input is not modified
    cfg = from_dict(RootCfg, stored, upgrade=True)
    assert cfg == RootCfg(name="old", task=GroupedCfg(2.0, OptimCfg(0.1, (0.5, 0.9))))
    both = {"task": {"lr": 0.1, "optim": {"lr": 0.2}}}  # a value at the new place wins
    assert from_dict(RootCfg, both, upgrade=True).task.optim.lr == 0.2
    with pytest.raises(ConfigError, match="the stored config sets 'task.knob', which was removed"):
        upgrade_dict(RootCfg, {"task": {"knob": True}})


def test_resume_reads_a_checkpoint_whose_config_had_the_old_keys(tmp_path: pathlib.Path) -> None:
    from dyna_geom.engine import Trainer
    from dyna_geom.engine.checkpoint import load_checkpoint, save_checkpoint

    from .engine_toy import ToyDataset, ToyTask

    train = TrainerConfig(epochs=1, batch_size=4, progress=False, ckpt_every_steps=2)
    cfg = RootCfg()
    Trainer(ToyTask(), ToyDataset(8), None, train, tmp_path, config=cfg).fit()
    path = tmp_path / "checkpoints" / "latest.pt"
    state = load_checkpoint(path, weights_only=False)
    task = state["config"]["task"]
    task["lr"] = task.pop("optim")["lr"]  # as an older version wrote it
    task["beta_pair"], task["knob"] = [0.9, 0.999], False
    state["meta"]["config_fingerprint"] = "older"
    save_checkpoint(path, state)
    resumed = Trainer(ToyTask(), ToyDataset(8), None, train, tmp_path, config=cfg)
    assert resumed.fit(resume="latest").step == 2  # the same config once upgraded: no refusal
    task["knob"] = True  # a run that used the removed option is not resumed as if it had not
    save_checkpoint(path, state)
    with pytest.raises(ConfigError, match="'task.knob', which was removed"):
        Trainer(ToyTask(), ToyDataset(8), None, train, tmp_path, config=cfg).fit(resume="latest")
