"""LPIPS (paper Sec. IV-B reports it beside PSNR and SSIM), computed only when its weights are here.

LPIPS v0.1, AlexNet variant (Zhang et al. 2018; the one 3DGS papers report): both images go
through AlexNet's convolutional layers, each of the five ReLU outputs is normalised to unit length
along its channels, and the squared differences are weighted per channel by the learned linear
heads, averaged over the image and summed over the layers. Two weight files are needed, and
nothing is downloaded during a run (a robot in the field is offline):

- the backbone: torchvision's ImageNet AlexNet checkpoint `alexnet-owt-7be5be79.pth` in torch's
  hub cache (`torch.hub.get_dir()/checkpoints/`, i.e. under $TORCH_HOME);
- the linear heads: `weights/v0.1/alex.pth` of the `lpips` package (`pip install --no-deps lpips`;
  only its weight file is read, the package is not imported).

Without either, the metric is left out and `load_lpips` says which file is missing. The network
is written here (a dozen layers) so that neither torchvision nor the package's code is needed.

    lpips, status = load_lpips("cpu")
    if lpips is not None:
        d = lpips(render, target)      # (H, W, 3) float in [0, 1] each -> float, lower is better
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

ALEXNET_CHECKPOINT = "alexnet-owt-7be5be79.pth"   # torchvision's AlexNet_Weights.IMAGENET1K_V1
# Input scaling of LPIPS v0.1 (on images in [-1, 1]).
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)


class AlexNetLpips(nn.Module):
    """LPIPS v0.1 over AlexNet: forward(x, y) on (N, 3, H, W) images in [-1, 1] -> (N,) distances."""

    # AlexNet's `features`: (index in torchvision's Sequential, in, out, kernel, stride, padding);
    # a ReLU follows every convolution, max pooling (3, stride 2) precedes convolutions 2 and 3.
    CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1),
             (8, 384, 256, 3, 1, 1), (10, 256, 256, 3, 1, 1))

    def __init__(self):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(i, o, k, s, p) for _, i, o, k, s, p in self.CONVS)
        self.heads = nn.ModuleList(nn.Conv2d(o, 1, 1, bias=False) for _, _, o, _, _, _ in self.CONVS)
        self.register_buffer("shift", torch.tensor(SHIFT)[None, :, None, None])
        self.register_buffer("scale", torch.tensor(SCALE)[None, :, None, None])

    def load_weights(self, alexnet_state: dict, heads_state: dict) -> "AlexNetLpips":
        for conv, (idx, *_) in zip(self.convs, self.CONVS):
            conv.weight.data.copy_(alexnet_state[f"features.{idx}.weight"])
            conv.bias.data.copy_(alexnet_state[f"features.{idx}.bias"])
        for k, head in enumerate(self.heads):   # the package's NetLinLayer: Dropout, then the 1x1 conv
            head.weight.data.copy_(heads_state[f"lin{k}.model.1.weight"])
        return self

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        h, out = (x - self.shift) / self.scale, []
        for k, conv in enumerate(self.convs):
            if k in (1, 2):
                h = F.max_pool2d(h, 3, 2)
            h = F.relu(conv(h))
            out.append(h)
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        d = 0.0
        for fx, fy, head in zip(self.features(x), self.features(y), self.heads):
            nx = fx / (fx.norm(dim=1, keepdim=True) + 1e-10)
            ny = fy / (fy.norm(dim=1, keepdim=True) + 1e-10)
            d = d + head((nx - ny) ** 2).mean(dim=(1, 2, 3))
        return d


class Lpips:
    """LPIPS distance between two (H, W, 3) images in [0, 1]."""

    def __init__(self, model: AlexNetLpips, device: torch.device):
        self.model = model.to(device).eval()
        self.device = device

    @torch.no_grad()
    def __call__(self, image: torch.Tensor, target: torch.Tensor) -> float:
        def nchw(x: torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(x).to(self.device, torch.float32).permute(2, 0, 1)[None] * 2.0 - 1.0
        return float(self.model(nchw(image), nchw(target))[0])


def weight_files() -> tuple[Path, Path | None]:
    """(AlexNet checkpoint in torch's hub cache, the lpips package's heads file or None)."""
    alexnet = Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_CHECKPOINT
    spec = importlib.util.find_spec("lpips")
    heads = Path(spec.origin).parent / "weights" / "v0.1" / "alex.pth" if spec and spec.origin else None
    return alexnet, heads


def load_lpips(device: torch.device | str = "cpu") -> tuple[Lpips | None, str]:
    """(metric, status): the metric when both weight files are present, else None and the reason
    (for metrics.json)."""
    alexnet, heads = weight_files()
    if heads is None or not heads.is_file():
        return None, "not computed: no LPIPS heads (pip install --no-deps lpips)"
    if not alexnet.is_file():
        return None, f"not computed: no AlexNet weights at {alexnet}"
    load = dict(map_location="cpu", weights_only=True)
    model = AlexNetLpips().load_weights(torch.load(alexnet, **load), torch.load(heads, **load))
    return Lpips(model, torch.device(device)), f"LPIPS v0.1 AlexNet ({alexnet.name}, {heads})"
