"""Shared fixtures: the tiny bundle's modules, in float32 and float64."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from mattransfer.bundle.export import build_modules
from mattransfer.bundle.graphs import GraphBuilder

MODELS = Path(__file__).resolve().parents[1]
TINY_CONFIG = MODELS / "configs" / "tiny.json"
TINY_BUNDLE = MODELS / "bundles" / "tiny"


@pytest.fixture(scope="session")
def tiny_config() -> dict:
    return json.loads(TINY_CONFIG.read_text())


@pytest.fixture(scope="session")
def tiny_modules(tiny_config):
    return build_modules(tiny_config, None, None)


@pytest.fixture(scope="session")
def tiny_builder(tiny_modules, tiny_config) -> GraphBuilder:
    g, vgg, _ = tiny_modules
    return GraphBuilder(g, vgg, tiny_config["refine_resolution"], tiny_config["rule_variants"])


@pytest.fixture(scope="session")
def tiny_builder64(tiny_config) -> GraphBuilder:
    g, vgg, _ = build_modules(tiny_config, None, None)
    g, vgg = g.double(), vgg.double()
    return GraphBuilder(g, vgg, tiny_config["refine_resolution"], tiny_config["rule_variants"])
