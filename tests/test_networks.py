"""The network architectures: GCViT against the paper's size, per-image global queries, the baseline."""

from __future__ import annotations

import importlib

import pytest
import torch

from benchctl.networks.cnn import ResNet, ResNetConfig
from benchctl.networks.estimator_net import ARCHITECTURES, EstimatorNet, architecture_config
from benchctl.networks.gcvit import GCViT, GCViTConfig, parameter_count, xxtiny


def test_xxtiny_has_the_papers_parameter_count():
    # Hatamizadeh et al. (2023), Table 1: GCViT-xxtiny, 12 M parameters at 224 px, 3 channels,
    # 1000 classes. The count is a property of the architecture alone, so a wrong depth,
    # width, MLP ratio, window or query generator moves it by far more than the rounding.
    config = GCViTConfig(**{**xxtiny(224, 1000).to_dict(), "in_channels": 3})
    assert config.window_px == (7, 7, 14, 7)  # the paper's windows at 224 px
    assert parameter_count(GCViT(config)) == pytest.approx(12.0e6, rel=0.01)


def test_compact_network_maps_a_frame_to_209_modes():
    for name in ARCHITECTURES:
        net = EstimatorNet(name, architecture_config(name, 96, 209))
        out = net(torch.zeros(2, 1, 96, 96))
        assert out.shape == (2, 209), name


def test_each_image_uses_its_own_global_query():
    # The global query generator summarises each image; a batch of several images must give
    # each the result it gets alone (tiling the queries over the batch would mix images).
    torch.manual_seed(0)
    net = GCViT(
        GCViTConfig(
            input_px=64, embed_dim=16, depths=(1, 2, 2, 2), num_heads=(1, 2, 2, 4), window_px=(4, 4, 4, 2), n_outputs=5
        )
    ).eval()
    x = torch.randn(3, 1, 64, 64)
    with torch.no_grad():
        together = net(x)
        alone = torch.cat([net(x[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-5)


def test_global_attention_reads_the_whole_map():
    # A change in one corner of the input must reach the output of a window in the opposite
    # corner in one stage only through the global query: the network's output depends on
    # every input pixel (checked on the gradient of one output).
    torch.manual_seed(1)
    net = GCViT(
        GCViTConfig(
            input_px=64, embed_dim=16, depths=(2, 2, 2, 2), num_heads=(1, 2, 2, 4), window_px=(4, 4, 4, 2), n_outputs=3
        )
    )
    x = torch.randn(1, 1, 64, 64, requires_grad=True)
    net(x)[0, 0].backward()
    grad = x.grad[0, 0].abs()
    assert (grad > 0).float().mean() > 0.99


@pytest.mark.parametrize(
    "input_px, windows, message",
    [(80, None, "whole number"), (96, (5, 3, 6, 3), "whole number"), (96, (2, 3, 6, 3), "power of two")],
)
def test_config_refuses_maps_that_do_not_tile(input_px, windows, message):
    config = GCViTConfig(input_px=input_px, window_px=windows or (7, 7, 14, 7))
    with pytest.raises(ValueError, match=message):
        GCViT(config)


def test_resnet_baseline_is_of_the_narrow_gcvits_size():
    gcvit = EstimatorNet("gcvit-narrow", architecture_config("gcvit-narrow", 96, 209))
    cnn = ResNet(ResNetConfig(input_px=96))
    assert 0.7 < parameter_count(cnn) / parameter_count(gcvit) < 1.4


@pytest.mark.skipif(
    importlib.util.find_spec("timm") is None,
    reason="timm is not installed (optional extra benchctl[timm]; on a CPU-only torch it cannot "
    "import: PyPI's torchvision wheels are CUDA builds)",
)
def test_matches_timms_gcvit_xxtiny():
    try:
        import timm
    except Exception as exc:  # timm imports torchvision, whose CUDA wheels fail on a CPU torch
        pytest.skip(f"timm does not import here: {exc}")
    theirs = timm.create_model("gcvit_xxtiny", pretrained=False, num_classes=209, in_chans=1)
    ours = GCViT(xxtiny(224, 209))
    assert parameter_count(ours) == pytest.approx(parameter_count(theirs), rel=0.005)
    assert ours(torch.zeros(1, 1, 224, 224)).shape == theirs(torch.zeros(1, 1, 224, 224)).shape
