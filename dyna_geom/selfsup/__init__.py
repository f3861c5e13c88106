"""The self-supervised depth application both recipes share, on top of the engine and the layers.

A recipe (``recipes/dyna_depthformer.py``, ``recipes/monodepth2.py``) names its config, its
presets and its depth network (from :mod:`dyna_geom.models`); everything else comes from here:

- :mod:`.task`        :class:`SelfSupervisedDepthTask` (poses, depth, motion field, objective),
  the task the engine's :class:`~dyna_geom.engine.Trainer` trains
- :mod:`.task_config` :class:`TaskConfig` and its groups :class:`OptimConfig`,
  :class:`ScheduleConfig`, :class:`AlignmentConfig`
- :mod:`.schedule`    :func:`schedule_at`: what a step does (motion field, rotation-only
  alignment), a pure function of the step and the :class:`TaskConfig`
- :mod:`.configs`     the shared settings: :class:`DataConfig`, :class:`LossConfig`,
  :class:`EvalConfig`, the ``cpu`` / ``smoke`` budgets
- :mod:`.builders`    settings -> objects: dataset, objective, pose network, evaluator
- :mod:`.evaluation`  depth and ego-motion on the test split, the row prior, the results table
- :mod:`.loader`      :class:`RecipeSpec`, :func:`build_task` (config -> task),
  :func:`load_task` (a trained model back from its file)
- :mod:`.predict`     depth for an image, a folder or a video
- :mod:`.export`      the ONNX graph, checked with onnxruntime
- :mod:`.cli`         ``train | evaluate | predict | export``

Layers point one way: this package imports :mod:`dyna_geom.engine` and the layer modules; the
engine imports nothing of it.
"""

from dyna_geom.selfsup.builders import (
    build_dataset,
    build_evaluator,
    build_motion_net,
    build_objective,
)
from dyna_geom.selfsup.configs import (
    DataConfig,
    EvalConfig,
    LossConfig,
    cpu_alignment,
    cpu_budget,
    cpu_optim,
    cpu_schedule,
    cpu_widths,
    smoke_budget,
)
from dyna_geom.selfsup.evaluation import (
    RowPrior,
    evaluate_depth,
    evaluate_pose,
    format_results_table,
    pose_test_dataset,
)
from dyna_geom.selfsup.loader import RecipeSpec, build_task, load_task, resolve_model_file
from dyna_geom.selfsup.schedule import Schedule, schedule_at
from dyna_geom.selfsup.task import SelfSupervisedDepthTask, split_frames
from dyna_geom.selfsup.task_config import AlignmentConfig, OptimConfig, ScheduleConfig, TaskConfig

__all__ = [
    "SelfSupervisedDepthTask",
    "TaskConfig",
    "OptimConfig",
    "ScheduleConfig",
    "AlignmentConfig",
    "split_frames",
    "Schedule",
    "schedule_at",
    "DataConfig",
    "LossConfig",
    "EvalConfig",
    "cpu_alignment",
    "cpu_budget",
    "cpu_optim",
    "cpu_schedule",
    "cpu_widths",
    "smoke_budget",
    "build_dataset",
    "build_evaluator",
    "build_motion_net",
    "build_objective",
    "RowPrior",
    "evaluate_depth",
    "evaluate_pose",
    "format_results_table",
    "pose_test_dataset",
    "RecipeSpec",
    "build_task",
    "load_task",
    "resolve_model_file",
]
