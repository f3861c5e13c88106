"""The task's settings in groups (``task.optim``, ``task.schedule``, ``task.alignment``): at most
ten top-level fields, the flat keys of earlier versions refused with the new key's name on the
command line and in YAML, and read into their new places from stored configs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from helpers import load_recipe

from dyna_geom.engine.config import (
    ConfigError,
    apply_overrides,
    from_dict,
    from_yaml,
    to_dict,
    upgrade_dict,
)
from dyna_geom.models import DepthModelConfig
from dyna_geom.selfsup import DataConfig, TaskConfig

DYNA = load_recipe("dyna_depthformer")
MONO = load_recipe("monodepth2")

#: The flat ``task`` section as 14e5630's cpu preset wrote it (the values of today's preset).
FLAT_CPU_TASK = {
    "min_depth": 0.1, "max_depth": 100.0, "use_motion": True, "refine_iterations": 1,
    "lr": 0.0005, "betas": [0.9, 0.999], "lr_drop_epoch": 5, "lr_drop_factor": 0.1,
    "freeze_pose_epoch": None, "weight_decay": 0.0, "motion_start_step": 300,
    "pose_source": "network", "supervision": "self", "pose_alignment": True,
    "test_alignment": True, "alignment_iterations": [10, 10, 5], "alignment_huber": 0.01,
    "alignment_translation": "speed", "alignment_rotation_steps": 300,
    "alignment_keep_scale": True, "alignment_hypotheses": [],
    "alignment_direction_grad": False, "pose_distillation": 0.01,
}  # fmt: skip


def test_task_config_has_at_most_ten_top_level_fields() -> None:
    names = [f.name for f in dataclasses.fields(TaskConfig)]
    assert len(names) <= 10, names
    assert {"optim", "schedule", "alignment"} <= set(names)


def test_every_flat_key_of_the_old_task_has_a_new_place_or_a_reason() -> None:
    retired = set(TaskConfig.MOVED_KEYS) | set(TaskConfig.REMOVED_KEYS)
    kept = {f.name for f in dataclasses.fields(TaskConfig)}
    assert set(FLAT_CPU_TASK) == retired | (kept & set(FLAT_CPU_TASK))
    valid = {"task." + k for k in _keys(TaskConfig)}
    for new in TaskConfig.MOVED_KEYS.values():
        assert "task." + new in valid, new


def _keys(cls: type, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if callable(f.default_factory) else f.default
        if dataclasses.is_dataclass(default):
            out += _keys(type(default), f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


@pytest.mark.parametrize("old, new", sorted(TaskConfig.MOVED_KEYS.items()))
def test_an_old_flat_key_on_the_command_line_names_the_new_one(old: str, new: str) -> None:
    value = FLAT_CPU_TASK[old]
    text = "none" if value is None else yaml.safe_dump(value, default_flow_style=True).strip()
    text = text.removesuffix("...").strip()
    with pytest.raises(ConfigError) as err:
        apply_overrides(DYNA.smoke(), [f"task.{old}={text}"])
    message = str(err.value)
    assert message == f"config key 'task.{old}' moved to 'task.{new}'"
    assert apply_overrides(DYNA.smoke(), [f"task.{new}={text}"])  # the new key takes it


def test_an_old_flat_key_in_a_yaml_file_names_the_new_one(tmp_path: Path) -> None:
    data = to_dict(MONO.smoke())
    data["task"]["lr"] = 1e-3
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"^config key 'task.lr' moved to 'task.optim.lr'$"):
        from_yaml(MONO.SPEC.config_cls, path)


@pytest.mark.parametrize(
    "override, why",
    [
        ("task.alignment_direction_grad=true", "direction gradient measured worse"),
        ("data.train_crop_width=128", "training crops were not adopted"),
        ("model.pose_translation_scale=1.0", "no better"),
    ],
)
def test_a_removed_option_says_why_it_went(override: str, why: str) -> None:
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^config key '{key}' was removed: .*{why}"):
        apply_overrides(DYNA.smoke(), [override])


def test_a_stored_flat_task_reads_into_the_groups() -> None:
    task = from_dict(TaskConfig, FLAT_CPU_TASK, upgrade=True)
    assert task == DYNA.cpu().task
    assert task.optim.lr == 5e-4 and task.schedule.rotation_only_steps == 300
    assert task.alignment.train and task.alignment.translation == "speed"
    with pytest.raises(ConfigError, match="moved to 'task.optim.lr'|moved to 'optim.lr'"):
        from_dict(TaskConfig, FLAT_CPU_TASK)  # not a stored config: the old key is refused


def test_a_stored_config_that_used_a_removed_option_is_refused_by_name() -> None:
    stored = dict(FLAT_CPU_TASK, alignment_direction_grad=True)
    with pytest.raises(ConfigError, match="'alignment_direction_grad', which was removed"):
        upgrade_dict(TaskConfig, stored)
    model = {"pose_translation_scale": 1.0}
    with pytest.raises(ConfigError, match="'pose_translation_scale', which was removed"):
        from_dict(DepthModelConfig, model, upgrade=True)
    assert from_dict(DataConfig, {"train_crop_width": None}, upgrade=True) == DataConfig()


def test_every_preset_reads_back_from_its_flat_form() -> None:
    """The presets, written flat as before the grouping, upgrade to exactly today's presets."""
    for recipe in (DYNA, MONO):
        for name in recipe.PRESETS.names():
            cfg = recipe.PRESETS.get(name)
            flat = to_dict(cfg)
            task = flat.pop("task")
            inverse = {new: old for old, new in TaskConfig.MOVED_KEYS.items()}
            flat_groups = ("optim", "schedule", "alignment")  # groups made of flat keys
            old_task = {k: v for k, v in task.items() if k not in flat_groups}  # gate: none
            for group in flat_groups:
                for key, value in task[group].items():
                    if f"{group}.{key}" in inverse:  # keys added since have no flat form
                        old_task[inverse[f"{group}.{key}"]] = value
            flat["task"] = old_task
            assert from_dict(type(cfg), flat, upgrade=True) == cfg, (recipe.SPEC.name, name)
