"""Differentiable GGX / Cook-Torrance renderer with the research code's conventions."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Light:
    """Light and camera as tensors, so a graph takes a preset or a job's own setup as input.

    kind: 0 = point light at `position`; 1 = directional light from direction `position`.
    """

    position: Tensor  # [3]
    camera: Tensor  # [3]
    power: Tensor  # [3]
    size: Tensor  # [1] plane size (world units covered by the map)
    kind: Tensor  # [1]

    @staticmethod
    def preset(name: str) -> "Light":
        p = LIGHT_PRESETS[name]
        return Light(*(torch.tensor(p[k], dtype=torch.float32) for k in
                       ("position", "camera", "power", "size", "kind")))

    def as_tuple(self) -> tuple[Tensor, ...]:
        return self.position, self.camera, self.power, self.size, self.kind


LIGHT_PRESETS: dict[str, dict[str, list[float]]] = {
    "point": {"position": [0.0, 0.0, 25.0], "camera": [0.0, 0.0, 25.0],
              "power": [3300.0, 3300.0, 3300.0], "size": [30.0], "kind": [0.0]},
    "dir": {"position": [0.0, 0.0, 1.0], "camera": [0.0, 0.0, 2.0],
            "power": [math.pi, math.pi, math.pi], "size": [1.0], "kind": [1.0]},
}

EPS = 1e-6


def split_maps(maps: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """[-1,1] map tensor -> albedo (sRGB, [0,1]), unit normal, roughness, specular."""
    albedo = (maps[:, 0:3] + 1) * 0.5
    nxy = maps[:, 3:5]
    nz = torch.sqrt(torch.clamp(1 - (nxy * nxy).sum(dim=1, keepdim=True), min=EPS))
    normal = torch.cat([nxy, nz], dim=1)
    normal = normal / torch.sqrt((normal * normal).sum(dim=1, keepdim=True))
    rough = (maps[:, 5:6] + 1) * 0.5
    spec = (maps[:, 6:9] + 1) * 0.5
    return albedo, normal, rough, spec


def map_images(maps: Tensor) -> Tensor:
    """The four maps as a batch of RGB images in [0,1] (the content and VGG-map losses see these)."""
    albedo, normal, rough, spec = split_maps(maps)
    return torch.cat([albedo, (normal + 1) * 0.5, rough.expand(-1, 3, -1, -1), spec], dim=0)


def plane_positions(res: int, size: Tensor) -> Tensor:
    """World positions of pixel centres on the plane z=0 as (x, -y, 0): [1, 3, res, res]."""
    c = (torch.arange(res, dtype=size.dtype) + 0.5) / res - 0.5
    y, x = torch.meshgrid(c, c, indexing="ij")
    p = torch.stack([x, -y, torch.zeros_like(x)], dim=0).unsqueeze(0)
    return p * size.view(1, 1, 1, 1)


def _normalize(v: Tensor) -> Tensor:
    return v / torch.sqrt((v * v).sum(dim=1, keepdim=True) + EPS)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(dim=1, keepdim=True)


def render(maps: Tensor, light: Light) -> Tensor:
    """Render [1,9,R,R] maps under `light`; returns an sRGB image [1,3,R,R] in [0,1]."""
    albedo, n, rough, f0 = split_maps(maps)
    res = maps.shape[-1]
    p = plane_positions(res, light.size)
    lpos = light.position.view(1, 3, 1, 1)
    kind = light.kind.view(1, 1, 1, 1)
    to_light = (1 - kind) * (lpos - p) + kind * lpos
    dist2 = (1 - kind) * _dot(lpos - p, lpos - p) + kind
    l = _normalize(to_light)
    v = _normalize(light.camera.view(1, 3, 1, 1) - p)
    h = _normalize(l + v)
    n_l = torch.clamp(_dot(n, l), min=EPS)
    n_v = torch.clamp(_dot(n, v), min=EPS)
    n_h = torch.clamp(_dot(n, h), min=EPS)
    v_h = torch.clamp(_dot(v, h), min=EPS)

    alpha = rough * rough
    a2 = alpha * alpha
    d = a2 / (math.pi * (n_h * n_h * (a2 - 1) + 1) ** 2)
    k = alpha * 0.5
    g = (n_l / (n_l * (1 - k) + k)) * (n_v / (n_v * (1 - k) + k))
    fresnel = f0 + (1 - f0) * torch.pow(2.0, (-5.55473 * v_h - 6.98316) * v_h)
    specular = d * fresnel * g / (4 * n_l * n_v)
    diffuse = torch.pow(torch.clamp(albedo, min=EPS), 2.2) / math.pi * (1 - f0)
    radiance = (diffuse + specular) * n_l / dist2 * light.power.view(1, 3, 1, 1)
    return torch.pow(torch.clamp(radiance, EPS, 1.0), 1 / 2.2)
