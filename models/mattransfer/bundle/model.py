"""The method as functions of tensors: constant features, and the loss terms of the projection,
transfer and per-pixel steps. The exporter traces these; the tests differentiate them in float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import losses, ops
from .generator import Generator
from .render import Light, map_images, render
from .vgg import VGG, layer_downscale

# Style slots: (scale divisor, layer), research layers and weights (REFERENCE.md).
STYLE_SLOTS: list[tuple[int, str]] = [
    (1, "relu1_1"), (1, "relu2_1"), (1, "relu3_1"), (1, "relu4_1"),
    (2, "relu1_1"), (2, "relu2_1"),
    (4, "relu1_1"), (4, "relu2_1"),
]
STYLE_SLOT_WEIGHTS = [5.0, 5.0, 5.0, 0.5, 5.0, 5.0, 5.0, 5.0]
STYLE_SCALES = (1, 2, 4)
CONTENT_LAYER = "relu4_2"
PROJECTION_LAYERS = ["relu1_2", "relu2_2", "relu3_2", "relu4_2"]
PROJECTION_SCALES = (1, 2)
# Per-pixel shifts in multiples of the coarsest style slot's cell keep sample indices exact.
SHIFT_MULTIPLE = max(scale * layer_downscale(layer) for scale, layer in STYLE_SLOTS)
# The per-pixel paths hold the maps to the reference's layout on a grid of this many cells per
# side: averaged over a cell, so finer detail is left to the style loss.
LAYOUT_CELLS = 32


def layout_factor(res: int) -> int:
    """Side in pixels of one layout cell at resolution `res`: the largest power of two with at
    least LAYOUT_CELLS cells per side (1 below that)."""
    f = 1
    while res % (2 * f) == 0 and res // (2 * f) >= LAYOUT_CELLS:
        f *= 2
    return f


def downscale(img: Tensor, factor: int) -> Tensor:
    while factor > 1:
        img = ops.avgpool2x2(img)
        factor //= 2
    return img


@dataclass
class StyleInputs:
    """Per style slot: directions [C,C], material indices [R,n], target projections [R,C,n]
    (sorted for Wasserstein) and rule weights [R]."""

    dirs: list[Tensor]
    idx: list[Tensor]
    tgt: list[Tensor]
    rule_w: list[Tensor]


class Method:
    def __init__(self, generator: Generator, vgg: VGG) -> None:
        self.G = generator
        self.vgg = vgg
        self.vgg_circular = vgg.with_padding("circular")

    # -- constant features (outside the gradient graphs) -------------------------------------
    def style_features(self, img: Tensor, vgg: VGG | None = None) -> list[Tensor]:
        vgg = vgg or self.vgg
        out: list[Tensor] = []
        for scale in STYLE_SCALES:
            layers = [l for s, l in STYLE_SLOTS if s == scale]
            feats = vgg(downscale(img, scale), layers)
            out.extend(feats[l] for l in layers)
        return out

    def content_features(self, maps: Tensor, vgg: VGG | None = None) -> Tensor:
        vgg = vgg or self.vgg
        return vgg(map_images(maps), [CONTENT_LAYER])[CONTENT_LAYER]

    def projection_features(self, maps: Tensor, light: Light) -> list[Tensor]:
        """Targets of the projection loss: map-VGG features at two scales, the rendering and
        its features."""
        imgs = map_images(maps)
        out: list[Tensor] = []
        for scale in PROJECTION_SCALES:
            f = self.vgg(downscale(imgs, scale), PROJECTION_LAYERS)
            out.extend(f[l] for l in PROJECTION_LAYERS)
        img = render(maps, light)
        out.append(img)
        f = self.vgg(img, PROJECTION_LAYERS)
        out.extend(f[l] for l in PROJECTION_LAYERS)
        return out

    # -- loss terms ------------------------------------------------------------------------
    def style_terms(self, img: Tensor, style: StyleInputs, loss: str, vgg: VGG) -> Tensor:
        feats = self.style_features(img, vgg)
        slot_losses = []
        for k, f in enumerate(feats):
            if loss == "wasserstein":
                slot_losses.append(losses.sliced_wasserstein(f, style.idx[k], style.tgt[k], style.dirs[k], style.rule_w[k]))
            elif loss == "cramer":
                slot_losses.append(losses.sliced_cramer(f, style.idx[k], style.tgt[k], style.dirs[k], style.rule_w[k]))
            else:
                raise ValueError(loss)
        return torch.stack(slot_losses)

    def material_terms(self, maps: Tensor, light: Light, content_tgt: Tensor, style: StyleInputs,
                       style_weight: Tensor, content_weight: Tensor, layer_weights: Tensor,
                       loss: str, vgg: VGG, shift: Tensor | None = None) -> dict[str, Tensor]:
        img = render(maps if shift is None else ops.wrap_shift(maps, shift), light)
        slots = self.style_terms(img, style, loss, vgg)
        # Scales are averaged: each scale's weighted layer sum, divided by the number of scales.
        style_loss = (slots * layer_weights).sum() / len(STYLE_SCALES)
        content = losses.l1(self.content_features(maps, vgg), content_tgt)
        total = style_weight.reshape(()) * style_loss + content_weight.reshape(()) * content
        return {"loss": total, "loss_style": style_loss, "loss_content": content, "loss_style_slots": slots}

    def transfer(self, w_plus: Tensor, noises: list[Tensor], light: Light, content_tgt: Tensor,
                 style: StyleInputs, style_weight: Tensor, content_weight: Tensor,
                 layer_weights: Tensor, loss: str) -> dict[str, Tensor]:
        maps = self.G.synthesize(w_plus, noises)
        return self.material_terms(maps, light, content_tgt, style, style_weight, content_weight,
                                   layer_weights, loss, self.vgg)

    def pixel(self, maps: Tensor, reference: Tensor, light: Light, content_tgt: Tensor,
              style: StyleInputs, style_weight: Tensor, content_weight: Tensor,
              layer_weights: Tensor, reference_weight: Tensor, smooth_weight: Tensor,
              shift: Tensor, loss: str) -> dict[str, Tensor]:
        """Per-pixel step: the maps are the variable.

        Every loss sees the maps as a tile: circular VGG padding, wrap-around smoothness, and the
        style rendering is of the maps seen from a random origin `shift` (a new one each step).
        A point-light rendering is not periodic, so without the shift the pixels next to the
        wrap boundary would always get the gradients of that one lighting jump and grow a seam.
        Style sample indices are positions in the shifted frame.

        The reference term compares the maps with `reference` averaged over layout cells
        (`layout_factor`): it keeps the input's layout (where the bricks and the grout are) while the
        style loss alone decides the texture inside a cell. A per-pixel L1 would pull the fine
        detail back towards the input's and fight the style loss."""
        maps = torch.clamp(maps, -1.0, 1.0)
        terms = self.material_terms(maps, light, content_tgt, style, style_weight, content_weight,
                                    layer_weights, loss, self.vgg_circular, shift)
        f = layout_factor(maps.shape[-1])
        ref = losses.l1(downscale(maps, f), downscale(reference, f))
        smooth = losses.normal_smoothness(maps)
        terms["loss_reference"] = ref
        terms["loss_smoothness"] = smooth
        terms["loss"] = terms["loss"] + reference_weight.reshape(()) * ref + smooth_weight.reshape(()) * smooth
        return terms

    def projection(self, w_plus: Tensor, noises: list[Tensor], target_maps: Tensor,
                   targets: list[Tensor], light: Light, map_weights: Tensor, vgg_weight: Tensor,
                   render_weight: Tensor) -> dict[str, Tensor]:
        maps = self.G.synthesize(w_plus, noises)
        n_map = len(PROJECTION_LAYERS) * len(PROJECTION_SCALES)
        map_terms = losses.map_l1(maps, target_maps, map_weights)
        imgs = map_images(maps)
        vgg_terms = []
        for i, scale in enumerate(PROJECTION_SCALES):
            f = self.vgg(downscale(imgs, scale), PROJECTION_LAYERS)
            vgg_terms += [losses.l1(f[l], targets[i * len(PROJECTION_LAYERS) + j]) for j, l in enumerate(PROJECTION_LAYERS)]
        vgg_loss = torch.stack(vgg_terms).sum()
        img = render(maps, light)
        f = self.vgg(img, PROJECTION_LAYERS)
        render_feat = torch.stack([losses.l1(f[l], targets[n_map + 1 + j]) for j, l in enumerate(PROJECTION_LAYERS)]).sum()
        vw = vgg_weight.reshape(())
        render_loss = losses.l1(img, targets[n_map]) + vw * render_feat
        total = map_terms + vw * vgg_loss + render_weight.reshape(()) * render_loss
        return {"loss": total, "loss_maps": map_terms, "loss_vgg": vgg_loss, "loss_render": render_loss}
