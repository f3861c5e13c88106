"""What a training step does, as a pure function of the step and the task's settings.

:func:`schedule_at` is the one definition of the task's staged training: the training step, the
validation and pictures that follow it, the evaluation and a model loaded from a checkpoint all
ask it, with the number of steps the task has completed
(:attr:`~dyna_geom.selfsup.SelfSupervisedDepthTask.step`), so none of them depends on what an
earlier call left behind.

Example:
    >>> from dyna_geom.selfsup import AlignmentConfig, ScheduleConfig, TaskConfig
    >>> cfg = TaskConfig(schedule=ScheduleConfig(motion_start_step=300, rotation_only_steps=300),
    ...                  alignment=AlignmentConfig(translation="speed"))
    >>> schedule_at(0, cfg)
    Schedule(motion_active=False, align_rotation_only=True, alignment_translation='none', gate_active=False)
    >>> schedule_at(300, cfg)
    Schedule(motion_active=True, align_rotation_only=False, alignment_translation='speed', gate_active=False)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

from dyna_geom.selfsup.task_config import AlignmentConfig, GateConfig, ScheduleConfig

__all__ = ["Schedule", "ScheduleSettings", "schedule_at"]


class ScheduleSettings(Protocol):
    """The settings :func:`schedule_at` reads (a :class:`~dyna_geom.selfsup.TaskConfig`):
    ``use_motion``, ``schedule.motion_start_step``, ``schedule.rotation_only_steps`` and
    ``alignment.translation``, ``gate.kind`` and ``gate.start_step``."""

    @property
    def use_motion(self) -> bool: ...
    @property
    def gate(self) -> GateConfig: ...
    @property
    def schedule(self) -> ScheduleConfig: ...
    @property
    def alignment(self) -> AlignmentConfig: ...


@dataclass(frozen=True)
class Schedule:
    """What the task does at one step.

    Attributes:
        motion_active: the motion field refines the warps (``use_motion`` and the step has
            reached ``schedule.motion_start_step``).
        align_rotation_only: the pose alignment refines the rotation only (the step is before
            ``schedule.rotation_only_steps``).
        alignment_translation: the alignment's translation mode at this step, in training and at
            test time: ``"none"`` while ``align_rotation_only``, else ``alignment.translation``.
        gate_active: a depth gate holds pixels back (``gate.kind`` is not ``"none"`` and the
            step has reached ``gate.start_step``).
    """

    motion_active: bool
    align_rotation_only: bool
    alignment_translation: Literal["full", "speed", "none"]
    gate_active: bool = False


def schedule_at(step: int, cfg: ScheduleSettings) -> Schedule:
    """The :class:`Schedule` of a task that has completed ``step`` training steps.

    Args:
        step: the number of training steps completed (0 before the first; a training step
            runs at the number completed before it, the trainer's ``StepInfo.step``).
        cfg: the task's settings (:class:`~dyna_geom.selfsup.TaskConfig`).

    Returns:
        The step's :class:`Schedule`.

    Raises:
        ValueError: a negative step.
    """
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    rotation_only = step < cfg.schedule.rotation_only_steps
    return Schedule(
        motion_active=cfg.use_motion and step >= cfg.schedule.motion_start_step,
        align_rotation_only=rotation_only,
        alignment_translation="none" if rotation_only else cfg.alignment.translation,
        gate_active=cfg.gate.kind != "none" and step >= cfg.gate.start_step,
    )
