"""VGG19 feature extractor (max pooling, zero or circular padding) that loads torchvision's
`vgg19` state dict or Gatys' `vgg_conv` weights, each with its own input normalisation."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor, nn

from . import ops

BLOCK_LAYERS = (2, 2, 4, 4, 4)
RESEARCH_WIDTHS = (64, 128, 256, 512, 512)
# Index of each conv in torchvision's `features` Sequential (conv, relu, ..., pool).
TORCHVISION_INDEX = [0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34]

NORMALISATION = {
    # RGB in [0,1], ImageNet mean/std.
    "torchvision": {"order": "rgb", "mean": (0.485, 0.456, 0.406), "std": (0.229, 0.224, 0.225), "scale": 1.0},
    # Gatys' vgg_conv: BGR, mean subtracted, times 255.
    "gatys": {"order": "bgr", "mean": (0.40760392, 0.45795686, 0.48501961), "std": (1.0, 1.0, 1.0), "scale": 255.0},
}


def layer_names() -> list[str]:
    return [f"{b + 1}_{i + 1}" for b, n in enumerate(BLOCK_LAYERS) for i in range(n)]


@dataclass
class VGGConfig:
    widths: tuple[int, ...] = RESEARCH_WIDTHS
    normalisation: str = "gatys"
    blocks: int = 5

    def to_dict(self) -> dict:
        return asdict(self)


def layer_channels(cfg: VGGConfig, layer: str) -> int:
    return cfg.widths[int(layer.removeprefix("relu").split("_")[0]) - 1]


def layer_downscale(layer: str) -> int:
    return 2 ** (int(layer.removeprefix("relu").split("_")[0]) - 1)


class VGG19(nn.Module):
    def __init__(self, cfg: VGGConfig = VGGConfig(), padding: str = "zeros") -> None:
        super().__init__()
        self.cfg = cfg
        self.padding = padding
        self.names = [n for n in layer_names() if int(n[0]) <= cfg.blocks]
        self.weights = nn.ParameterDict()
        self.biases = nn.ParameterDict()
        in_ch = 3
        for name in self.names:
            out_ch = cfg.widths[int(name[0]) - 1]
            self.weights[name] = nn.Parameter(torch.empty(out_ch, in_ch, 3, 3))
            self.biases[name] = nn.Parameter(torch.zeros(out_ch))
            in_ch = out_ch
        norm = NORMALISATION[cfg.normalisation]
        self.register_buffer("mean", torch.tensor(norm["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(norm["std"]).view(1, 3, 1, 1), persistent=False)
        self.scale = norm["scale"]
        self.bgr = norm["order"] == "bgr"

    def with_padding(self, padding: str) -> "VGG19":
        """A view of the same weights with another padding mode (weights are shared)."""
        other = VGG19.__new__(VGG19)
        nn.Module.__init__(other)
        other.cfg, other.padding, other.names = self.cfg, padding, self.names
        other.weights, other.biases = self.weights, self.biases
        other.register_buffer("mean", self.mean, persistent=False)
        other.register_buffer("std", self.std, persistent=False)
        other.scale, other.bgr = self.scale, self.bgr
        return other

    def random_init(self, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name in self.names:
                w = self.weights[name]
                std = (2.0 / (w.shape[0] * 9)) ** 0.5  # kaiming normal, fan_out, as torchvision
                w.copy_(torch.randn(w.shape, generator=g) * std)
                self.biases[name].zero_()

    def normalise(self, img: Tensor) -> Tensor:
        if self.bgr:
            img = img.flip(1)
            mean = self.mean.flip(1)
        else:
            mean = self.mean
        return (img - mean) / self.std * self.scale

    def forward(self, img: Tensor, layers: list[str]) -> dict[str, Tensor]:
        """Features `relu<b>_<i>` for the requested layers; stops after the deepest one."""
        wanted = set(layers)
        last = max(self.names.index(l.removeprefix("relu")) for l in layers)
        x = self.normalise(img)
        out: dict[str, Tensor] = {}
        prev_block = 1
        for name in self.names[: last + 1]:
            block = int(name[0])
            if block != prev_block:
                x = ops.maxpool2x2(x)
                prev_block = block
            x = torch.relu(ops.conv2d(ops.pad(x, 1, self.padding), self.weights[name], self.biases[name]))
            if f"relu{name}" in wanted:
                out[f"relu{name}"] = x
        return out

    # -- loaders -----------------------------------------------------------------------------
    def load_torchvision(self, state: dict[str, Tensor]) -> None:
        """torchvision `vgg19().state_dict()`: `features.N.weight/bias`; the classifier is not
        part of a feature extractor and is skipped; every other key must match."""
        own = {}
        expected = set()
        for i, name in enumerate(layer_names()):
            for kind in ("weight", "bias"):
                key = f"features.{TORCHVISION_INDEX[i]}.{kind}"
                expected.add(key)
                if name in self.names:
                    own[(name, kind)] = key
        keys = {k for k in state if not k.startswith("classifier.")}
        missing, unexpected = expected - keys, keys - expected
        if missing or unexpected:
            raise KeyError(f"not a torchvision vgg19 state dict: missing {sorted(missing)[:6]}, "
                           f"unexpected {sorted(unexpected)[:6]}")
        self._copy(own, state)

    def load_gatys(self, state: dict[str, Tensor]) -> None:
        """Gatys' `vgg_conv.pth`: `conv<b>_<i>.weight/bias` for the 16 convs."""
        expected = {f"conv{n}.{k}" for n in layer_names() for k in ("weight", "bias")}
        keys = set(state)
        missing, unexpected = expected - keys, keys - expected
        if missing or unexpected:
            raise KeyError(f"not a Gatys vgg_conv state dict: missing {sorted(missing)[:6]}, "
                           f"unexpected {sorted(unexpected)[:6]}")
        self._copy({(n, k): f"conv{n}.{k}" for n in self.names for k in ("weight", "bias")}, state)

    def _copy(self, mapping: dict[tuple[str, str], str], state: dict[str, Tensor]) -> None:
        with torch.no_grad():
            for (name, kind), key in mapping.items():
                dst = self.weights[name] if kind == "weight" else self.biases[name]
                if tuple(state[key].shape) != tuple(dst.shape):
                    raise ValueError(f"{key}: shape {tuple(state[key].shape)} != {tuple(dst.shape)}")
                dst.copy_(state[key])
