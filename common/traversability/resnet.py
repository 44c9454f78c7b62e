"""ResNet-18 (BasicBlock, layers 1-4) with torchvision's parameter names, without torchvision.

The names (conv1, bn1, layer1.0.conv1, ..., layer2.0.downsample.0/1, fc) match
torchvision.models.resnet18 exactly, so an ImageNet state_dict saved from torchvision loads
into `ResNet18` (strict on the encoder keys; `fc` is optional). torchvision itself is not
imported: its wheels do not match this torch.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

STAGE_CHANNELS = (64, 128, 256, 512)


def fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A conv (with bias) equal to conv followed by bn in eval mode."""
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                      conv.dilation, conv.groups, bias=True).to(conv.weight.device)
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    with torch.no_grad():
        fused.weight.copy_(conv.weight.detach() * scale.reshape(-1, 1, 1, 1))
        fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias.detach())
    return fused


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)

    def fuse(self) -> None:
        self.conv1, self.bn1 = fold_bn(self.conv1, self.bn1), nn.Identity()
        self.conv2, self.bn2 = fold_bn(self.conv2, self.bn2), nn.Identity()
        if self.downsample is not None:
            self.downsample = nn.Sequential(fold_bn(self.downsample[0], self.downsample[1]))


class ResNet18(nn.Module):
    """The torchvision ResNet-18 layout; `features` returns the output of every stage."""

    def __init__(self, num_classes: int | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        for i, planes in enumerate(STAGE_CHANNELS, start=1):
            stride = 1 if i == 1 else 2
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(inplanes, planes, stride), BasicBlock(planes, planes)))
            inplanes = planes
        self.fc = None
        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(512, num_classes)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def stages(self) -> list[nn.Sequential]:
        return [self.layer1, self.layer2, self.layer3, self.layer4]

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        """conv1-bn1-relu at 1/2 resolution (before the max-pool)."""
        return self.relu(self.bn1(self.conv1(x)))

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.stem(x))
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fc is None:
            raise RuntimeError("ResNet18 built without a classifier head (num_classes=None)")
        return self.fc(torch.flatten(self.avgpool(self.features(x)[-1]), 1))

    def fuse(self) -> None:
        """Fold every BatchNorm into its conv (inference only; the state_dict names change)."""
        self.conv1, self.bn1 = fold_bn(self.conv1, self.bn1), nn.Identity()
        for stage in self.stages:
            for block in stage:
                block.fuse()

    def load_imagenet(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Load torchvision weights: every encoder key must be there with its shape; fc.* is ignored."""
        encoder = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}
        own = {k: v for k, v in self.state_dict().items() if not k.startswith("fc.")}
        missing = sorted(set(own) - set(encoder))
        unexpected = sorted(set(encoder) - set(own))
        wrong = sorted(k for k in set(own) & set(encoder) if tuple(own[k].shape) != tuple(encoder[k].shape))
        if missing or unexpected or wrong:
            raise ValueError(
                f"not a ResNet-18 state_dict: missing {missing[:5]}, unexpected {unexpected[:5]}, "
                f"wrong shape {wrong[:5]}"
            )
        self.load_state_dict(encoder, strict=False)


def load_imagenet_file(model: ResNet18, path: str | Path) -> None:
    """Load a local torchvision ResNet-18 ImageNet file (e.g. resnet18-f37072fd.pth); never downloads."""
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    model.load_imagenet(state)
