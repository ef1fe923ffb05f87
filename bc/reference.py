"""The reference paper's models (icsa-hua/Ecomobility---Behavior_Cloning_Model), rebuilt so their weights load here.

Its ``PolicyNet`` is ``self.backbone`` + ``self.policy``: the backbone is a torchvision ResNet-50 without
its classifier (``nn.Sequential(*list(resnet50.children())[:-1])``, 2048 features) or MobileNetV3-Large's
``features`` + ``avgpool`` (960); the policy is ``Linear(feat, 512), ReLU, Linear(512, 4)`` giving logits
over fwd/left/right/stop, which is edgebc's action order. It reads RGB resized to 224 with ImageNet
normalisation and is saved with ``torch.save(model.state_dict())``, so these factories have exactly its
parameter names. Its XGBoost pipeline embeds frames with the ImageNet ResNet-50 (``resnet50_embeddings``).

    edge-export --torch edgebc.bc.reference:policynet_resnet50 --weights policy.pth \\
        --input-spec 224x224,scale=imagenet --out bundle
"""

from __future__ import annotations

from torch import nn

#: The paper's input: RGB at 224 x 224, ImageNet mean/std (``--input-spec`` for these factories).
INPUT_SPEC = "224x224,scale=imagenet"


class PolicyNet(nn.Module):
    """``backbone`` -> flatten -> ``policy``: logits over the four actions (the paper's forward pass)."""

    def __init__(self, backbone: nn.Module, feat_dim: int, num_actions: int = 4):
        super().__init__()
        self.backbone = backbone
        self.policy = nn.Sequential(nn.Linear(feat_dim, 512), nn.ReLU(), nn.Linear(512, num_actions))

    def forward(self, x):
        feats = self.backbone(x)
        if isinstance(feats, (list, tuple)):
            feats = feats[0]
        return self.policy(feats.flatten(1))


def _resnet50_trunk() -> nn.Sequential:
    from torchvision import models

    return nn.Sequential(*list(models.resnet50(weights=None).children())[:-1])


def policynet_resnet50(num_actions: int = 4) -> PolicyNet:
    """The paper's PolicyNet with the ResNet-50 backbone (2048 features); random weights until a state dict loads."""
    return PolicyNet(_resnet50_trunk(), 2048, num_actions)


def policynet_mobilenet_v3(num_actions: int = 4) -> PolicyNet:
    """The paper's PolicyNet with the MobileNetV3-Large backbone (960 features)."""
    from torchvision import models

    base = models.mobilenet_v3_large(weights=None)
    return PolicyNet(nn.Sequential(base.features, base.avgpool), 960, num_actions)


class Embeddings(nn.Module):
    """A trunk whose pooled features are the embedding (N x D), as the paper's XGBoost pipeline extracts them."""

    def __init__(self, trunk: nn.Module):
        super().__init__()
        self.model = trunk

    def forward(self, x):
        return self.model(x).flatten(1)


def resnet50_embeddings() -> Embeddings:
    """The paper's XGBoost pipeline's extractor: ResNet-50 without its classifier, 2048 features per frame.

    Its state dict is torchvision's ``resnet50`` minus ``fc`` under the prefix ``model.``; ``--weights`` also
    takes a plain torchvision ResNet-50 state dict (the ``fc`` entries are dropped, the prefix added).
    """
    return Embeddings(_resnet50_trunk())


def adapt_state_dict(module: nn.Module, state: dict) -> dict:
    """Map a torchvision ResNet-50 state dict (``conv1.weight``, ..., ``fc.*``) onto ``Embeddings``' names."""
    if not isinstance(module, Embeddings) or any(k.startswith("model.") for k in state):
        return state
    names = [n for n, _ in module.model.named_children()]  # "0".."8": conv1, bn1, relu, maxpool, layer1..4, avgpool
    tv = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4", "avgpool"]
    rename = dict(zip(tv, names))
    out = {}
    for k, v in state.items():
        head, _, rest = k.partition(".")
        if head in rename:
            out[f"model.{rename[head]}.{rest}"] = v
    return out
