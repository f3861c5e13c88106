"""ResNetEncoder: torchvision-compatible keys, strides/channels, weight loading and errors.

Provenance of the reference numbers: torchvision's documented parameter counts
(resnet18 11,689,512; resnet34 21,797,672; resnet50 25,557,032, classifier included; the
classifier has 512*1000+1000 resp. 2048*1000+1000 parameters). The key list below is written
by hand from torchvision's naming (conv1/bn1, layerK.J.convI/bnI, layerK.0.downsample.{0,1}).
"""

from __future__ import annotations

import pytest
import torch

from dyna_geom.nn.resnet import ResNetEncoder

TV_PARAMS = {18: 11_689_512, 34: 21_797_672, 50: 25_557_032}
FC_PARAMS = {18: 513_000, 34: 513_000, 50: 2_049_000}
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _bn(prefix, c):
    return {f"{prefix}.{n}": (() if n == "num_batches_tracked" else (c,)) for n in BN}


def torchvision_resnet18_spec():
    """(key -> shape) of torchvision.models.resnet18().state_dict(), written out by hand."""
    spec = {"conv1.weight": (64, 3, 7, 7), **_bn("bn1", 64)}
    cin = 64
    for k, c in enumerate((64, 128, 256, 512), start=1):
        for j in range(2):
            p = f"layer{k}.{j}"
            spec[f"{p}.conv1.weight"] = (c, cin if j == 0 else c, 3, 3)
            spec.update(_bn(f"{p}.bn1", c))
            spec[f"{p}.conv2.weight"] = (c, c, 3, 3)
            spec.update(_bn(f"{p}.bn2", c))
            if j == 0 and k > 1:
                spec[f"{p}.downsample.0.weight"] = (c, cin, 1, 1)
                spec.update(_bn(f"{p}.downsample.1", c))
        cin = c
    spec["fc.weight"] = (1000, 512)
    spec["fc.bias"] = (1000,)
    return spec


def _fake_checkpoint(spec, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in spec.items():
        if k.endswith("num_batches_tracked"):
            out[k] = torch.tensor(7)
        elif k.endswith("running_var"):
            out[k] = torch.rand(shape, generator=g) + 0.5
        else:
            out[k] = torch.randn(shape, generator=g)
    return out


@pytest.mark.parametrize("num_layers", [18, 34, 50])
def test_parameter_counts_match_torchvision_without_fc(num_layers):
    enc = ResNetEncoder(num_layers)
    n = sum(p.numel() for p in enc.parameters())
    assert n == TV_PARAMS[num_layers] - FC_PARAMS[num_layers]


def test_state_dict_keys_match_torchvision_resnet18():
    spec = torchvision_resnet18_spec()
    own = ResNetEncoder(18).state_dict()
    expected = {k: v for k, v in spec.items() if not k.startswith("fc.")}
    assert set(own) == set(expected)
    for k, shape in expected.items():
        assert tuple(own[k].shape) == shape, k


def test_resnet50_key_names():
    keys = set(ResNetEncoder(50).state_dict())
    for k in [
        "layer1.0.conv3.weight",
        "layer1.0.downsample.0.weight",
        "layer1.0.downsample.1.running_var",
        "layer4.2.bn3.num_batches_tracked",
    ]:
        assert k in keys
    assert not any(k.startswith("fc.") or k in ("mean", "std") for k in keys)


@pytest.mark.parametrize("num_layers", [18, 34, 50])
def test_strides_and_channels(num_layers):
    enc = ResNetEncoder(num_layers).eval()
    with torch.no_grad():
        feats = enc(torch.rand(2, 3, 64, 96))
    assert len(feats) == 5
    for f, c, s in zip(feats, enc.num_channels, (2, 4, 8, 16, 32)):
        assert f.shape == (2, c, 64 // s, 96 // s)
    assert enc.num_channels[-1] == (2048 if num_layers == 50 else 512)


def test_two_input_images():
    enc = ResNetEncoder(18, num_input_images=2).eval()
    assert enc.conv1.weight.shape == (64, 6, 7, 7)
    with torch.no_grad():
        feats = enc(torch.rand(1, 6, 32, 64))
    assert feats[4].shape == (1, 512, 1, 2)
    with pytest.raises(ValueError, match="image"):
        enc(torch.rand(1, 3, 32, 64))


def test_normalisation_inside():
    enc = ResNetEncoder(18)
    x = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1).expand(1, 3, 8, 8)
    assert torch.allclose((x - enc.mean) / enc.std, torch.zeros(1, 3, 8, 8))


def test_load_fake_torchvision_checkpoint(tmp_path):
    sd = _fake_checkpoint(torchvision_resnet18_spec())
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    enc = ResNetEncoder(18, weights=path)
    own = enc.state_dict()
    for k, v in own.items():
        assert torch.equal(v, sd[k]), k
    # wrapped {"state_dict": ...} also loads
    torch.save({"state_dict": sd}, tmp_path / "wrapped.pth")
    assert torch.equal(
        ResNetEncoder(18, weights=tmp_path / "wrapped.pth").conv1.weight, sd["conv1.weight"]
    )


def test_load_pair_input_repeats_conv1(tmp_path):
    sd = _fake_checkpoint(torchvision_resnet18_spec())
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    enc = ResNetEncoder(18, num_input_images=2, weights=path).eval()
    w = sd["conv1.weight"]
    torch.testing.assert_close(enc.conv1.weight, torch.cat([w, w], 1) / 2)
    single = ResNetEncoder(18, weights=path).eval().double()
    enc = enc.double()
    img = torch.rand(1, 3, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(enc(torch.cat([img, img], 1))[0], single(img)[0])


def test_weight_errors_name_the_path(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ResNetEncoder(18, weights=missing)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth"):
        ResNetEncoder(18, weights=garbage)
    notsd = tmp_path / "list.pth"
    torch.save([1, 2, 3], notsd)
    with pytest.raises(ValueError, match="list.pth.*not a state_dict"):
        ResNetEncoder(18, weights=notsd)
    sd = _fake_checkpoint(torchvision_resnet18_spec())
    wrong = tmp_path / "r18.pth"
    torch.save(sd, wrong)
    with pytest.raises(ValueError, match=r"r18.pth.*ResNet-50.*missing key"):
        ResNetEncoder(50, weights=wrong)
    bad = dict(sd)
    bad["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    del bad["bn1.bias"]
    bad["extra.weight"] = torch.zeros(1)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"bad.pth.*bn1.bias.*extra.weight.*layer1.0.conv1.weight"):
        ResNetEncoder(18, weights=tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="num_layers"):
        ResNetEncoder(101)


def test_width_scales_every_stage_and_refuses_torchvision_weights(tmp_path) -> None:
    import torch

    from dyna_geom.nn import ResNetEncoder

    enc = ResNetEncoder(18, width=32)
    assert enc.num_channels == [32, 32, 64, 128, 256]
    feats = enc(torch.rand(1, 3, 64, 96))
    assert [f.shape[1] for f in feats] == enc.num_channels
    full = ResNetEncoder(18).state_dict()
    assert set(enc.state_dict()) == set(full)  # same key names, narrower tensors
    path = tmp_path / "r18.pth"
    torch.save(full, path)
    import pytest

    with pytest.raises(ValueError, match="shape mismatch"):
        ResNetEncoder(18, weights=path, width=32)
    with pytest.raises(ValueError, match="width must be >= 8"):
        ResNetEncoder(18, width=4)


def test_max_pool_channels_last_route_equals_nchw() -> None:
    """The stem's max pool, computed channels-last on a CPU for speed, gives the NCHW pool's
    values, layout and gradient (ties included: a ReLU output is zero over whole windows)."""
    torch.manual_seed(0)
    enc = ResNetEncoder(18, width=8)
    x = torch.relu(torch.randn(2, 8, 10, 14, dtype=torch.float64)).requires_grad_(True)
    g = torch.rand(2, 8, 5, 7, dtype=torch.float64)
    out = enc._max_pool(x)
    (grad,) = torch.autograd.grad(out, x, g)
    ref = enc.maxpool(x)
    (ref_grad,) = torch.autograd.grad(ref, x, g)
    assert torch.equal(out, ref) and out.is_contiguous()
    assert torch.equal(grad, ref_grad)
