"""ResNet-18 encoder: torchvision's state_dict layout loads without torchvision."""
import pytest
import torch

from common.traversability.resnet import ResNet18, load_imagenet_file

# torchvision.models.resnet18().state_dict(): every key and shape, written out.
TORCHVISION_RESNET18_KEYS = [
    ('conv1.weight', (64, 3, 7, 7)),
    ('bn1.weight', (64,)),
    ('bn1.bias', (64,)),
    ('bn1.running_mean', (64,)),
    ('bn1.running_var', (64,)),
    ('bn1.num_batches_tracked', ()),
    ('layer1.0.conv1.weight', (64, 64, 3, 3)),
    ('layer1.0.bn1.weight', (64,)),
    ('layer1.0.bn1.bias', (64,)),
    ('layer1.0.bn1.running_mean', (64,)),
    ('layer1.0.bn1.running_var', (64,)),
    ('layer1.0.bn1.num_batches_tracked', ()),
    ('layer1.0.conv2.weight', (64, 64, 3, 3)),
    ('layer1.0.bn2.weight', (64,)),
    ('layer1.0.bn2.bias', (64,)),
    ('layer1.0.bn2.running_mean', (64,)),
    ('layer1.0.bn2.running_var', (64,)),
    ('layer1.0.bn2.num_batches_tracked', ()),
    ('layer1.1.conv1.weight', (64, 64, 3, 3)),
    ('layer1.1.bn1.weight', (64,)),
    ('layer1.1.bn1.bias', (64,)),
    ('layer1.1.bn1.running_mean', (64,)),
    ('layer1.1.bn1.running_var', (64,)),
    ('layer1.1.bn1.num_batches_tracked', ()),
    ('layer1.1.conv2.weight', (64, 64, 3, 3)),
    ('layer1.1.bn2.weight', (64,)),
    ('layer1.1.bn2.bias', (64,)),
    ('layer1.1.bn2.running_mean', (64,)),
    ('layer1.1.bn2.running_var', (64,)),
    ('layer1.1.bn2.num_batches_tracked', ()),
    ('layer2.0.conv1.weight', (128, 64, 3, 3)),
    ('layer2.0.bn1.weight', (128,)),
    ('layer2.0.bn1.bias', (128,)),
    ('layer2.0.bn1.running_mean', (128,)),
    ('layer2.0.bn1.running_var', (128,)),
    ('layer2.0.bn1.num_batches_tracked', ()),
    ('layer2.0.conv2.weight', (128, 128, 3, 3)),
    ('layer2.0.bn2.weight', (128,)),
    ('layer2.0.bn2.bias', (128,)),
    ('layer2.0.bn2.running_mean', (128,)),
    ('layer2.0.bn2.running_var', (128,)),
    ('layer2.0.bn2.num_batches_tracked', ()),
    ('layer2.0.downsample.0.weight', (128, 64, 1, 1)),
    ('layer2.0.downsample.1.weight', (128,)),
    ('layer2.0.downsample.1.bias', (128,)),
    ('layer2.0.downsample.1.running_mean', (128,)),
    ('layer2.0.downsample.1.running_var', (128,)),
    ('layer2.0.downsample.1.num_batches_tracked', ()),
    ('layer2.1.conv1.weight', (128, 128, 3, 3)),
    ('layer2.1.bn1.weight', (128,)),
    ('layer2.1.bn1.bias', (128,)),
    ('layer2.1.bn1.running_mean', (128,)),
    ('layer2.1.bn1.running_var', (128,)),
    ('layer2.1.bn1.num_batches_tracked', ()),
    ('layer2.1.conv2.weight', (128, 128, 3, 3)),
    ('layer2.1.bn2.weight', (128,)),
    ('layer2.1.bn2.bias', (128,)),
    ('layer2.1.bn2.running_mean', (128,)),
    ('layer2.1.bn2.running_var', (128,)),
    ('layer2.1.bn2.num_batches_tracked', ()),
    ('layer3.0.conv1.weight', (256, 128, 3, 3)),
    ('layer3.0.bn1.weight', (256,)),
    ('layer3.0.bn1.bias', (256,)),
    ('layer3.0.bn1.running_mean', (256,)),
    ('layer3.0.bn1.running_var', (256,)),
    ('layer3.0.bn1.num_batches_tracked', ()),
    ('layer3.0.conv2.weight', (256, 256, 3, 3)),
    ('layer3.0.bn2.weight', (256,)),
    ('layer3.0.bn2.bias', (256,)),
    ('layer3.0.bn2.running_mean', (256,)),
    ('layer3.0.bn2.running_var', (256,)),
    ('layer3.0.bn2.num_batches_tracked', ()),
    ('layer3.0.downsample.0.weight', (256, 128, 1, 1)),
    ('layer3.0.downsample.1.weight', (256,)),
    ('layer3.0.downsample.1.bias', (256,)),
    ('layer3.0.downsample.1.running_mean', (256,)),
    ('layer3.0.downsample.1.running_var', (256,)),
    ('layer3.0.downsample.1.num_batches_tracked', ()),
    ('layer3.1.conv1.weight', (256, 256, 3, 3)),
    ('layer3.1.bn1.weight', (256,)),
    ('layer3.1.bn1.bias', (256,)),
    ('layer3.1.bn1.running_mean', (256,)),
    ('layer3.1.bn1.running_var', (256,)),
    ('layer3.1.bn1.num_batches_tracked', ()),
    ('layer3.1.conv2.weight', (256, 256, 3, 3)),
    ('layer3.1.bn2.weight', (256,)),
    ('layer3.1.bn2.bias', (256,)),
    ('layer3.1.bn2.running_mean', (256,)),
    ('layer3.1.bn2.running_var', (256,)),
    ('layer3.1.bn2.num_batches_tracked', ()),
    ('layer4.0.conv1.weight', (512, 256, 3, 3)),
    ('layer4.0.bn1.weight', (512,)),
    ('layer4.0.bn1.bias', (512,)),
    ('layer4.0.bn1.running_mean', (512,)),
    ('layer4.0.bn1.running_var', (512,)),
    ('layer4.0.bn1.num_batches_tracked', ()),
    ('layer4.0.conv2.weight', (512, 512, 3, 3)),
    ('layer4.0.bn2.weight', (512,)),
    ('layer4.0.bn2.bias', (512,)),
    ('layer4.0.bn2.running_mean', (512,)),
    ('layer4.0.bn2.running_var', (512,)),
    ('layer4.0.bn2.num_batches_tracked', ()),
    ('layer4.0.downsample.0.weight', (512, 256, 1, 1)),
    ('layer4.0.downsample.1.weight', (512,)),
    ('layer4.0.downsample.1.bias', (512,)),
    ('layer4.0.downsample.1.running_mean', (512,)),
    ('layer4.0.downsample.1.running_var', (512,)),
    ('layer4.0.downsample.1.num_batches_tracked', ()),
    ('layer4.1.conv1.weight', (512, 512, 3, 3)),
    ('layer4.1.bn1.weight', (512,)),
    ('layer4.1.bn1.bias', (512,)),
    ('layer4.1.bn1.running_mean', (512,)),
    ('layer4.1.bn1.running_var', (512,)),
    ('layer4.1.bn1.num_batches_tracked', ()),
    ('layer4.1.conv2.weight', (512, 512, 3, 3)),
    ('layer4.1.bn2.weight', (512,)),
    ('layer4.1.bn2.bias', (512,)),
    ('layer4.1.bn2.running_mean', (512,)),
    ('layer4.1.bn2.running_var', (512,)),
    ('layer4.1.bn2.num_batches_tracked', ()),
    ('fc.weight', (1000, 512)),
    ('fc.bias', (1000,)),
]


def torchvision_state_dict(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in TORCHVISION_RESNET18_KEYS:
        if key.endswith("num_batches_tracked"):
            out[key] = torch.tensor(7)
        elif key.endswith("running_var"):
            out[key] = torch.rand(shape, generator=g) + 0.5
        else:
            out[key] = torch.randn(shape, generator=g)
    return out


def test_parameter_names_match_torchvision():
    own = {k: tuple(v.shape) for k, v in ResNet18(num_classes=1000).state_dict().items()}
    assert own == {k: tuple(s) for k, s in TORCHVISION_RESNET18_KEYS}
    encoder_only = set(ResNet18().state_dict())
    assert encoder_only == {k for k, _ in TORCHVISION_RESNET18_KEYS if not k.startswith("fc.")}


def test_imagenet_file_loads_into_the_encoder(tmp_path):
    state = torchvision_state_dict()
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)
    model = ResNet18()
    load_imagenet_file(model, path)
    loaded = model.state_dict()
    for key, _ in TORCHVISION_RESNET18_KEYS:
        if not key.startswith("fc."):
            assert torch.equal(loaded[key], state[key]), key


def test_incomplete_or_misshapen_weights_are_refused():
    state = torchvision_state_dict()
    del state["layer3.1.bn2.running_mean"]
    with pytest.raises(ValueError, match="missing.*layer3.1.bn2.running_mean"):
        ResNet18().load_imagenet(state)
    state = torchvision_state_dict()
    state["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    with pytest.raises(ValueError, match="wrong shape.*layer1.0.conv1.weight"):
        ResNet18().load_imagenet(state)


def test_stage_shapes_and_bn_fusion_preserve_the_output():
    torch.manual_seed(0)
    model = ResNet18()
    model.load_imagenet(torchvision_state_dict())
    model.eval()
    x = torch.rand(1, 3, 240, 424)
    with torch.inference_mode():
        feats = model.features(x)
        assert [tuple(f.shape[1:]) for f in feats] == [(64, 60, 106), (128, 30, 53), (256, 15, 27), (512, 8, 14)]
        model.fuse()
        fused = model.features(x)
    for a, b in zip(feats, fused):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-3 * float(a.abs().max()))


def test_travnet_encoder_takes_imagenet_weights(tmp_path):
    from common.traversability.travnet import TravNet

    state = torchvision_state_dict(seed=3)
    torch.save(state, tmp_path / "imagenet.pth")
    net = TravNet("rgbd")
    load_imagenet_file(net.encoder, tmp_path / "imagenet.pth")
    assert torch.equal(net.state_dict()["encoder.layer4.1.conv2.weight"], state["layer4.1.conv2.weight"])
