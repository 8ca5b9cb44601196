"""The package's subpackages import one way: each may import only itself and the layers below it
in `LAYERS`, so the bundle (what the exporter is made from) never reaches into training, and
training never into evaluation. Every import statement counts, those inside functions too."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "mattransfer"
# Top to bottom; a layer may import the layers of later rows and itself, never an earlier one.
LAYERS = ["evaluation", "training", "bundle"]
ROOT = Path(__file__).resolve().parents[1] / PACKAGE


def rank(layer: str) -> int | None:
    return LAYERS.index(layer) if layer in LAYERS else None


def module_path(root: Path, file: Path) -> tuple[tuple[str, ...], bool]:
    """A file's module path and whether it is a package: `training/procedural/__init__.py` ->
    (mattransfer, training, procedural), True."""
    parts = (PACKAGE, *file.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        return parts[:-1], True
    return parts, False


def imported(module: tuple[str, ...], is_package: bool, text: str) -> list[tuple[str, ...]]:
    """The modules of this package that the code names in `import` and `from ... import`, relative
    ones resolved, anywhere in the file. `from mattransfer import x` counts as importing `x`."""
    package = module if is_package else module[:-1]
    out = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out += [tuple(a.name.split(".")) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if node.level > len(package):
                    raise ValueError(f"{'.'.join(module)}: relative import above {PACKAGE}")
                base = package[:len(package) - node.level + 1]
            else:
                base = ()
            target = base + (tuple(node.module.split(".")) if node.module else ())
            if target == (PACKAGE,):
                out += [target + (a.name,) for a in node.names]
            else:
                out.append(target)
    return [t for t in out if t[0] == PACKAGE and len(t) > 1]


def violations(files: list[tuple[tuple[str, ...], bool, str]]) -> list[str]:
    """Every import that goes up, as `module: layer -> layer`."""
    bad = []
    for module, is_package, text in files:
        name = ".".join(module)
        if module == (PACKAGE,):
            # Every layer's import runs the package's __init__ first: it imports no layer.
            bad += [f"{name}: {PACKAGE} -> {t[1]}" for t in imported(module, is_package, text)]
            continue
        own = rank(module[1])
        if own is None:
            bad.append(f"{name}: `{module[1]}` is not in LAYERS")
            continue
        for target in imported(module, is_package, text):
            used = target[1]
            if used == module[1]:
                continue
            r = rank(used)
            if r is None or r < own:
                bad.append(f"{name}: {module[1]} -> {used}")
    return sorted(set(bad))


def test_imports_run_one_way():
    files = [(*module_path(ROOT, p), p.read_text()) for p in sorted(ROOT.rglob("*.py"))]
    assert len(files) > 25, f"found only {len(files)} files"
    assert {m[1] for m, _, _ in files if len(m) > 1} == set(LAYERS)
    bad = violations(files)
    assert not bad, "imports against LAYERS:\n  " + "\n  ".join(bad)


def test_the_check_sees_upward_imports():
    def file(name: str, text: str, is_package: bool = False) -> tuple[tuple[str, ...], bool, str]:
        return tuple(name.split(".")), is_package, text

    files = [
        file("mattransfer.bundle.export", "from mattransfer.training.train import atomic_save"),
        file("mattransfer.bundle.graphs", "def f():\n    from ..evaluation import quality\n"),
        file("mattransfer.bundle.model", "import mattransfer.training.glo as glo"),
        file("mattransfer.training.glo", "from .. import evaluation"),
        file("mattransfer.training.procedural.maps", "from ...evaluation.report import seam_stats"),
        file("mattransfer.training", "from ..evaluation import report", is_package=True),
        file("mattransfer.training.train", "from mattransfer import bundle, evaluation"),
        file("mattransfer.util", "import torch"),
        file("mattransfer", "from . import bundle", is_package=True),
        # Allowed: downward, within the layer, outside the package, and in strings and comments.
        file("mattransfer.evaluation.report", "from ..training.train import load_generator\nfrom . import quality"),
        file("mattransfer.evaluation.bench", "def f():\n    from ..bundle import ops\n    import mattransfer.bundle"),
        file("mattransfer.training.train", "from ..bundle.export import sha256_file\nfrom .procedural import sample"),
        file("mattransfer.training.procedural", "from .maps import augment", is_package=True),
        file("mattransfer.training.procedural.families", "from ..align import align_to"),
        file("mattransfer.bundle.vgg", "import numpy\nfrom . import ops\n# from ..training import glo"),
        file("mattransfer.bundle.losses", 's = "from mattransfer.evaluation import quality"'),
    ]
    assert violations(files) == [
        "mattransfer.bundle.export: bundle -> training",
        "mattransfer.bundle.graphs: bundle -> evaluation",
        "mattransfer.bundle.model: bundle -> training",
        "mattransfer.training.glo: training -> evaluation",
        "mattransfer.training.procedural.maps: training -> evaluation",
        "mattransfer.training.train: training -> evaluation",
        "mattransfer.training: training -> evaluation",
        "mattransfer.util: `util` is not in LAYERS",
        "mattransfer: mattransfer -> bundle",
    ]
