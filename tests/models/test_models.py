"""dyna_geom.models: the two depth networks behind the DepthNet protocol, and what the recipes
share (one task assembly, the cpu widths, memory-lean flags passed at construction)."""

from __future__ import annotations

import inspect

import pytest
import torch
from helpers import load_recipe
from torch import nn

from dyna_geom.engine.config import apply_overrides
from dyna_geom.models import (
    DepthModelConfig,
    DepthNet,
    DynaDepthNet,
    DynaDepthNetConfig,
    SingleFrameDepthNet,
)
from dyna_geom.selfsup import SelfSupervisedDepthTask, build_task, cpu_widths

DYNA, MONO = load_recipe("dyna_depthformer"), load_recipe("monodepth2")
TINY = {"encoder_width": 8, "pose_width": 8, "decoder_channels": (4, 4, 8, 8, 16)}
ATTN = {"encoder_layers": 18, "num_heads": 2, "num_points": 2, "attention_dim": 8}


def _inputs(
    B: int = 2,
) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    img, src = torch.rand(B, 3, 64, 96, generator=g), torch.rand(B, 3, 64, 96, generator=g)
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, 2, 3] = -0.1
    K = torch.tensor([[55.7, 0.0, 47.5], [0.0, 122.9, 31.5], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)
    return img, [src], [T], K


@pytest.mark.parametrize(
    ("net", "uses_sources"),
    [
        (lambda: SingleFrameDepthNet(DepthModelConfig(**TINY)), False),
        (lambda: DynaDepthNet(DynaDepthNetConfig(**TINY, **ATTN), 0.1, 100.0), True),
        (
            lambda: DynaDepthNet(
                DynaDepthNetConfig(**TINY, **ATTN, cross_attention=False), 0.1, 100.0
            ),
            False,
        ),
    ],
)
def test_networks_follow_the_protocol_and_uses_sources_says_what_the_depth_reads(
    net, uses_sources: bool
) -> None:
    torch.manual_seed(0)
    model = net().eval()
    with torch.no_grad():  # zero-initialised projections (the attention starts as identity)
        for p in model.parameters():
            if not p.any():
                nn.init.normal_(p, std=0.1)
    assert isinstance(model, DepthNet) and model.uses_sources is uses_sources
    img, src, T, K = _inputs()
    with torch.no_grad():
        out = model(img, src, T, K)
        alone = model(img, [], [], K)
        other = model(img, [torch.rand_like(src[0])], T, K)
    assert sorted(out["disp"]) == [0, 1, 2, 3] and out["disp"][0].shape == (2, 1, 64, 96)
    changed = not torch.equal(out["disp"][0], other["disp"][0])
    assert changed is uses_sources  # a network that says it ignores the sources does
    if not uses_sources:
        torch.testing.assert_close(out["disp"][0], alone["disp"][0], rtol=0, atol=0)


def test_task_refuses_a_depth_network_without_the_protocol() -> None:
    class NoFlag(nn.Module):
        def forward(self, image_tgt, images_src, src_T_tgt, K):  # type: ignore[no-untyped-def]
            return {"disp": {0: image_tgt[:, :1]}, "coarse_disp": None}

    cfg = MONO.smoke()
    task = MONO.build_task(cfg)
    with pytest.raises(TypeError, match="uses_sources"):
        SelfSupervisedDepthTask(NoFlag(), task.motion_net, task.objective, cfg.task)


def test_no_recipe_class_is_a_torch_module() -> None:
    for recipe in (DYNA, MONO):
        own = [
            obj
            for _, obj in inspect.getmembers(recipe, inspect.isclass)
            if obj.__module__ == recipe.__name__
        ]
        assert own, recipe.__name__  # its config classes
        assert not [c for c in own if issubclass(c, nn.Module)], own
    assert DYNA.ModelConfig is DynaDepthNetConfig  # the recipe's name for it still works
    assert issubclass(MONO.ModelConfig, DepthModelConfig)


def test_both_recipes_build_their_task_through_the_one_assembly() -> None:
    dyna, mono = DYNA.build_task(DYNA.smoke()), MONO.build_task(MONO.smoke())
    assert type(dyna.depth_net) is DynaDepthNet and type(mono.depth_net) is SingleFrameDepthNet
    same = build_task(DYNA.smoke(), DynaDepthNet)
    assert same.state_dict().keys() == dyna.state_dict().keys()
    with pytest.raises(ValueError, match="use_motion"):
        MONO.build_task(apply_overrides(MONO.smoke(), ["task.use_motion=true"]))


def test_memory_lean_flags_are_construction_arguments_of_both_networks() -> None:
    on = ["model.checkpoint_encoder=true", "model.checkpoint_refinement=true"]
    for recipe in (DYNA, MONO):
        task = recipe.build_task(apply_overrides(recipe.smoke(), on))
        assert task.depth_net.encoder.checkpoint_blocks and task.motion_net.checkpoint_refinement
        task = recipe.build_task(recipe.smoke())
        assert not (
            task.depth_net.encoder.checkpoint_blocks or task.motion_net.checkpoint_refinement
        )


def test_cpu_presets_share_the_widths() -> None:
    for cfg in (DYNA.cpu(), MONO.cpu()):
        for name, value in cpu_widths().items():
            assert getattr(cfg.model, name) == value, (cfg, name)
