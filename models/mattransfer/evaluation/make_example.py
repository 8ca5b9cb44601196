"""Write the project's own example job: a procedural (synthetic-looking) tileable material and a
CC0 photo from scikit-image as the target, both free to redistribute.

    python -m mattransfer.evaluation.make_example --out ../examples
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from ..training.procedural import DATASET_VERSION, sample


def save_maps(maps: np.ndarray, out: Path) -> None:
    """maps [9,R,R] in [-1,1] -> PNG files in the research layout (normal stored (n+1)/2)."""
    v = (maps + 1) / 2
    nx, ny = maps[3], maps[4]
    nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, 1))
    normal = np.stack([nx, ny, nz]) * 0.5 + 0.5
    planes = {"albedo": v[0:3], "normal": normal, "roughness": v[5:6], "specular": v[6:9]}
    for name, p in planes.items():
        img = (np.clip(p, 0, 1) * 255 + 0.5).astype(np.uint8).transpose(1, 2, 0)
        Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img).save(out / f"{name}.png")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--family", default="bricks")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--target", default="gravel", help="scikit-image texture photo: brick, grass or gravel")
    args = ap.parse_args(argv)
    import skimage

    out = Path(args.out)
    mat = out / "material"
    mat.mkdir(parents=True, exist_ok=True)
    maps = sample(args.family, args.res, np.random.default_rng(args.seed))
    save_maps(maps, mat)
    photo = Path(skimage.__file__).parent / "data" / f"{args.target}.png"
    Image.open(photo).convert("RGB").resize((256, 256), Image.LANCZOS).save(mat / "target.png")
    (out / "README.md").write_text(
        f"# Example job\n\n`material/` holds a procedural {args.family} material ({DATASET_VERSION}, seed {args.seed}, "
        f"{args.res} px, made by `python -m mattransfer.evaluation.make_example`) and `target.png`, "
        f"the scikit-image `{args.target}.png` "
        "texture photo (CC0), resized to 256 px. Both may be redistributed.\n")
    spec = {"projection": {"iterations": 100}, "transfer": {"iterations": 150}, "seed": 42, "preview_every": 25,
            "outputs": {"formats": ["png8", "png16"]}}
    (out / "spec.json").write_text(json.dumps(spec, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
