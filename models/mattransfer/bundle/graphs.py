"""The bundle's graphs as flat tensor functions with named, documented inputs and outputs.

Each `GraphSpec` is what the manifest publishes and what the exporter traces: `fn` takes the
inputs in order and returns the outputs in order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from .generator import Generator
from .model import (
    CONTENT_LAYER,
    PROJECTION_LAYERS,
    PROJECTION_SCALES,
    SHIFT_MULTIPLE,
    STYLE_SLOTS,
    Method,
    StyleInputs,
    layout_factor,
)
from .render import Light, render
from .vgg import VGG, layer_channels, layer_downscale


@dataclass
class TensorSpec:
    name: str
    shape: list[int]
    dtype: str  # "float32" | "int64"
    meaning: str

    def example(self, gen: torch.Generator) -> Tensor:
        if self.dtype == "int64":
            raise ValueError("int64 examples are built by the graph's example function")
        return torch.randn(self.shape, generator=gen)

    def to_dict(self) -> dict:
        return {"name": self.name, "shape": self.shape, "dtype": self.dtype, "meaning": self.meaning}


@dataclass
class GraphSpec:
    name: str
    kind: str  # forward | projection | transfer | pixel | refine
    purpose: str
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    fn: Callable[..., tuple[Tensor, ...]]
    resolution: int
    variables: list[str] = field(default_factory=list)  # inputs whose gradients are outputs
    extra: dict = field(default_factory=dict)  # loss, max_rules, ...

    def manifest(self) -> dict:
        d = {"file": f"{self.name}.onnx", "kind": self.kind, "purpose": self.purpose,
             "resolution": self.resolution,
             "inputs": [t.to_dict() for t in self.inputs],
             "outputs": [t.to_dict() for t in self.outputs]}
        if self.variables:
            d["variables"] = self.variables
        d.update(self.extra)
        return d


LIGHT_INPUTS = [
    TensorSpec("light_pos", [3], "float32", "point light position, or direction towards a directional light"),
    TensorSpec("camera_pos", [3], "float32", "camera position"),
    TensorSpec("light_power", [3], "float32", "light power (RGB)"),
    TensorSpec("plane_size", [1], "float32", "world size of the material plane"),
    TensorSpec("light_kind", [1], "float32", "0 = point light, 1 = directional light"),
]


def light_from(args: list[Tensor]) -> Light:
    return Light(*args)


def maps_spec(name: str, res: int, meaning: str) -> TensorSpec:
    return TensorSpec(name, [1, 9, res, res], "float32", meaning)


def style_slot_shapes(vgg: VGG, res: int) -> list[dict]:
    slots = []
    for k, (scale, layer) in enumerate(STYLE_SLOTS):
        size = res // scale // layer_downscale(layer)
        slots.append({"index": k, "scale": scale, "layer": layer, "channels": layer_channels(vgg.cfg, layer),
                      "height": size, "width": size, "samples": size * size})
    return slots


class GraphBuilder:
    """Builds every graph of a bundle from the generator and the VGG."""

    def __init__(self, generator: Generator, vgg: VGG, refine_resolution: int, rule_variants: list[int],
                 extra_refine_resolutions: list[int] | None = None):
        self.G = generator
        self.vgg = vgg
        self.method = Method(generator, vgg)
        self.res = generator.cfg.resolution
        self.refine_res = refine_resolution
        # The default refinement resolution first; a spec may ask for any of these.
        self.refine_resolutions = [refine_resolution] + [r for r in (extra_refine_resolutions or [])
                                                         if r != refine_resolution]
        self.rule_variants = rule_variants

    # -- input groups ------------------------------------------------------------------------
    def latent_inputs(self) -> list[TensorSpec]:
        cfg = self.G.cfg
        specs = [TensorSpec("w_plus", [1, cfg.n_latent, cfg.style_dim], "float32", "W+ latent")]
        for i, s in enumerate(self.G.noise_shapes):
            specs.append(TensorSpec(f"noise_{i:02d}", list(s), "float32", f"noise map {i} of the generator"))
        return specs

    def style_inputs(self, res: int, rules: int, loss: str) -> list[TensorSpec]:
        specs = []
        tgt_meaning = ("target projections, sorted along the last axis" if loss == "wasserstein"
                       else "target projections (order free)")
        for slot in style_slot_shapes(self.vgg, res):
            k, c, n = slot["index"], slot["channels"], slot["samples"]
            specs += [
                TensorSpec(f"dirs_{k}", [c, c], "float32", f"unit projection directions (columns) for slot {k}"),
                TensorSpec(f"mat_idx_{k}", [rules, n], "int64", f"per rule, material sample indices into the flattened {slot['height']}x{slot['width']} positions"),
                TensorSpec(f"tgt_proj_{k}", [rules, c, n], "float32", f"per rule, {tgt_meaning}"),
                TensorSpec(f"rule_weight_{k}", [rules], "float32", "1 for an active rule, 0 for an unused or empty rule"),
            ]
        return specs

    def weight_inputs(self) -> list[TensorSpec]:
        return [
            TensorSpec("style_weight", [1], "float32", "weight of the style loss"),
            TensorSpec("content_weight", [1], "float32", "weight of the content loss"),
            TensorSpec("style_layer_weights", [len(STYLE_SLOTS)], "float32", "weight of each style slot"),
        ]

    def content_shape(self, res: int) -> list[int]:
        s = res // layer_downscale(CONTENT_LAYER)
        return [4, layer_channels(self.vgg.cfg, CONTENT_LAYER), s, s]

    # -- graphs ----------------------------------------------------------------------------
    def all(self) -> list[GraphSpec]:
        graphs = [self.generator_graph(), self.render_graph(self.res), self.render_graph(self.refine_res),
                  self.style_features_graph(self.res), self.style_features_graph(self.refine_res),
                  self.content_features_graph(self.res, "zeros"),
                  self.content_features_graph(self.res, "circular"),
                  self.content_features_graph(self.refine_res, "circular"),
                  self.projection_features_graph(), self.projection_graph()]
        for loss in ("wasserstein", "cramer"):
            for r in self.rule_variants:
                graphs.append(self.transfer_graph(loss, r))
                graphs.append(self.pixel_graph(loss, r, self.res, "pixel"))
                graphs.append(self.pixel_graph(loss, r, self.refine_res, "refine"))
        for res in self.refine_resolutions[1:]:
            graphs += [self.render_graph(res), self.style_features_graph(res),
                       self.content_features_graph(res, "circular")]
            graphs += [self.pixel_graph(loss, r, res, "refine") for loss in ("wasserstein", "cramer")
                       for r in self.rule_variants]
        return graphs

    @staticmethod
    def refine_graph_name(loss: str, rules: int, res: int, default_res: int) -> str:
        """`refine_<loss>_r<rules>` at the default refinement resolution, `..._<res>` otherwise."""
        base = f"refine_{loss}_r{rules}"
        return base if res == default_res else f"{base}_{res}"

    def generator_graph(self) -> GraphSpec:
        lat = self.latent_inputs()

        def fn(w_plus: Tensor, *noises: Tensor) -> tuple[Tensor, ...]:
            return (self.G.synthesize(w_plus, list(noises)),)

        return GraphSpec("generator", "forward", "latent -> material maps", lat,
                         [maps_spec("maps", self.res, "generated maps in [-1,1]")], fn, self.res)

    def render_graph(self, res: int) -> GraphSpec:
        def fn(maps: Tensor, *light: Tensor) -> tuple[Tensor, ...]:
            return (render(maps, light_from(list(light))),)

        return GraphSpec(f"render_{res}", "forward", "maps + light -> sRGB rendering",
                         [maps_spec("maps", res, "maps in [-1,1]")] + LIGHT_INPUTS,
                         [TensorSpec("image", [1, 3, res, res], "float32", "rendering in [0,1]")], fn, res)

    def style_features_graph(self, res: int) -> GraphSpec:
        slots = style_slot_shapes(self.vgg, res)

        def fn(image: Tensor) -> tuple[Tensor, ...]:
            return tuple(self.method.style_features(image))

        return GraphSpec(f"style_features_{res}", "forward",
                         "target image -> VGG features of every style slot (zero padding)",
                         [TensorSpec("image", [1, 3, res, res], "float32", "sRGB image in [0,1]")],
                         [TensorSpec(f"style_{s['index']}", [1, s["channels"], s["height"], s["width"]], "float32",
                                     f"{s['layer']} at scale 1/{s['scale']}") for s in slots], fn, res)

    def content_features_graph(self, res: int, padding: str) -> GraphSpec:
        vgg = self.vgg if padding == "zeros" else self.method.vgg_circular
        name = f"content_features_{res}" if padding == "zeros" else f"content_features_circular_{res}"

        def fn(maps: Tensor) -> tuple[Tensor, ...]:
            return (self.method.content_features(maps, vgg),)

        return GraphSpec(name, "forward", f"maps -> {CONTENT_LAYER} of the four map images ({padding} padding)",
                         [maps_spec("maps", res, "maps in [-1,1]")],
                         [TensorSpec("content", self.content_shape(res), "float32",
                                     "features of albedo, normal, roughness, specular images")], fn, res)

    def projection_target_specs(self) -> list[TensorSpec]:
        specs = []
        for scale in PROJECTION_SCALES:
            for l in PROJECTION_LAYERS:
                s = self.res // scale // layer_downscale(l)
                specs.append(TensorSpec(f"map_feat_s{scale}_{l}", [4, layer_channels(self.vgg.cfg, l), s, s], "float32",
                                        f"{l} of the target map images at scale 1/{scale}"))
        specs.append(TensorSpec("render_target", [1, 3, self.res, self.res], "float32", "rendering of the target maps"))
        for l in PROJECTION_LAYERS:
            s = self.res // layer_downscale(l)
            specs.append(TensorSpec(f"render_feat_{l}", [1, layer_channels(self.vgg.cfg, l), s, s], "float32",
                                    f"{l} of the target rendering"))
        return specs

    def projection_features_graph(self) -> GraphSpec:
        def fn(maps: Tensor, *light: Tensor) -> tuple[Tensor, ...]:
            return tuple(self.method.projection_features(maps, light_from(list(light))))

        return GraphSpec("projection_features", "forward", "target maps + light -> constant inputs of the projection step",
                         [maps_spec("maps", self.res, "target maps in [-1,1]")] + LIGHT_INPUTS,
                         self.projection_target_specs(), fn, self.res)

    def projection_graph(self) -> GraphSpec:
        lat = self.latent_inputs()
        nl = len(lat)
        targets = self.projection_target_specs()
        inputs = lat + [maps_spec("target_maps", self.res, "maps to reproduce")] + targets + LIGHT_INPUTS + [
            TensorSpec("map_weights", [4], "float32", "L1 weights of albedo, normal, roughness, specular"),
            TensorSpec("vgg_weight", [1], "float32", "weight of each VGG L1 term"),
            TensorSpec("render_weight", [1], "float32", "weight of the rendering term"),
        ]
        nt = len(targets)

        def terms(args: list[Tensor]) -> dict[str, Tensor]:
            w, noises = args[0], list(args[1:nl])
            tm = args[nl]
            tg = list(args[nl + 1: nl + 1 + nt])
            rest = args[nl + 1 + nt:]
            light = light_from(list(rest[:5]))
            return self.method.projection(w, noises, tm, tg, light, rest[5], rest[6], rest[7])

        term_specs = [TensorSpec("loss", [], "float32", "total loss"),
                      TensorSpec("loss_maps", [], "float32", "weighted per-map L1"),
                      TensorSpec("loss_vgg", [], "float32", "VGG L1 of the map images, scales 1 and 1/2"),
                      TensorSpec("loss_render", [], "float32", "L1 + VGG L1 of the rendering")]
        return self._gradient_graph("projection", "projection", "projection step: reproduce the input maps",
                                    inputs, lat, term_specs, terms, self.res, {})

    def transfer_graph(self, loss: str, rules: int) -> GraphSpec:
        lat = self.latent_inputs()
        nl = len(lat)
        content = TensorSpec("content_target", self.content_shape(self.res), "float32",
                             "content features of the input maps (content_features graph)")
        style = self.style_inputs(self.res, rules, loss)
        inputs = lat + LIGHT_INPUTS + [content] + style + self.weight_inputs()

        def terms(args: list[Tensor]) -> dict[str, Tensor]:
            w, noises = args[0], list(args[1:nl])
            light = light_from(list(args[nl:nl + 5]))
            ct = args[nl + 5]
            st, weights = self._style_args(args[nl + 6:])
            return self.method.transfer(w, noises, light, ct, st, *weights, loss)

        return self._gradient_graph(f"transfer_{loss}_r{rules}", "transfer",
                                    f"transfer step on the latent, sliced {loss}, up to {rules} rule(s)",
                                    inputs, lat, self._material_term_specs(), terms, self.res,
                                    {"loss": loss, "max_rules": rules, "prior": "gan"})

    def pixel_graph(self, loss: str, rules: int, res: int, kind: str) -> GraphSpec:
        var = [maps_spec("maps", res, "the maps being optimised, in [-1,1]")]
        content = TensorSpec("content_target", self.content_shape(res), "float32",
                             "content features of the input maps (content_features_circular graph)")
        inputs = var + [maps_spec("reference_maps", res, "maps the result is regularised towards")] + LIGHT_INPUTS + [
            content] + self.style_inputs(res, rules, loss) + self.weight_inputs() + [
            TensorSpec("reference_weight", [1], "float32", "weight of the L1 towards reference_maps, both averaged over "
                       f"layout cells of {layout_factor(res)}x{layout_factor(res)} px"),
            TensorSpec("smooth_weight", [1], "float32", "weight of the normal smoothness term"),
            TensorSpec("shift", [2], "int64", f"origin (rows, columns) of the wrapped view the style loss renders, "
                       f"drawn anew each step; a multiple of {SHIFT_MULTIPLE} keeps the style sample indices, "
                       "which are positions in that view, exact at every slot")]

        def terms(args: list[Tensor]) -> dict[str, Tensor]:
            maps, ref = args[0], args[1]
            light = light_from(list(args[2:7]))
            ct = args[7]
            st, weights = self._style_args(args[8:-3])
            return self.method.pixel(maps, ref, light, ct, st, *weights, args[-3], args[-2], args[-1], loss)

        specs = self._material_term_specs() + [
            TensorSpec("loss_reference", [], "float32", "L1 towards the reference maps' layout (cell averages)"),
            TensorSpec("loss_smoothness", [], "float32", "wrap-around total variation of the normals")]
        purpose = ("per-pixel step at the generator resolution (the per-pixel prior)" if kind == "pixel"
                   else "per-pixel refinement at the refinement resolution")
        name = (self.refine_graph_name(loss, rules, res, self.refine_res) if kind == "refine"
                else f"{kind}_{loss}_r{rules}")
        return self._gradient_graph(name, kind, f"{purpose}, sliced {loss}, up to {rules} rule(s)",
                                    inputs, var, specs, terms, res,
                                    {"loss": loss, "max_rules": rules, "prior": "pixel"})

    # -- helpers ---------------------------------------------------------------------------
    @staticmethod
    def _material_term_specs() -> list[TensorSpec]:
        return [TensorSpec("loss", [], "float32", "total loss"),
                TensorSpec("loss_style", [], "float32", "style loss (scales averaged)"),
                TensorSpec("loss_content", [], "float32", "content loss"),
                TensorSpec("loss_style_slots", [len(STYLE_SLOTS)], "float32", "unweighted loss of each style slot")]

    @staticmethod
    def _style_args(args: tuple[Tensor, ...] | list[Tensor]) -> tuple[StyleInputs, tuple[Tensor, Tensor, Tensor]]:
        n = len(STYLE_SLOTS)
        st = StyleInputs(dirs=[args[4 * k] for k in range(n)], idx=[args[4 * k + 1] for k in range(n)],
                         tgt=[args[4 * k + 2] for k in range(n)], rule_w=[args[4 * k + 3] for k in range(n)])
        rest = args[4 * n:]
        return st, (rest[0], rest[1], rest[2])

    @staticmethod
    def _gradient_graph(name: str, kind: str, purpose: str, inputs: list[TensorSpec], variables: list[TensorSpec],
                        term_specs: list[TensorSpec], terms: Callable[[list[Tensor]], dict[str, Tensor]],
                        res: int, extra: dict) -> GraphSpec:
        nv = len(variables)
        term_names = [t.name for t in term_specs]

        def loss_fn(*args: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
            t = terms(list(args))
            return t["loss"], tuple(t[n] for n in term_names)

        def fn(*args: Tensor) -> tuple[Tensor, ...]:
            grads, (_, aux) = torch.func.grad_and_value(loss_fn, argnums=tuple(range(nv)), has_aux=True)(*args)
            return tuple(aux) + tuple(grads)

        outputs = term_specs + [TensorSpec(f"grad_{v.name}", v.shape, "float32", f"gradient of loss w.r.t. {v.name}")
                                for v in variables]
        return GraphSpec(name, kind, purpose, inputs, outputs, fn, res, [v.name for v in variables], extra)
