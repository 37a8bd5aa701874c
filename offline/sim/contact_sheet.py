"""Contact sheet: 16 random synthetic samples, each image beside its colour-coded link mask.

    python -m offline.sim.contact_sheet --out reports/contact_sheet.png            # render 16 now
    python -m offline.sim.contact_sheet --data data/train --out reports/sheet.png  # from a dataset

Mask colours: background black, base_link grey, link_1..link_6 red, orange, yellow, green,
cyan, blue (tool included in link_6), distractors magenta.  Under each pair: the image
index and the per-link visibility (base, A1..A6 links).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PALETTE = np.array([
    [0, 0, 0],        # background
    [150, 150, 150],  # base_link
    [230, 40, 40],    # link_1
    [255, 150, 20],   # link_2
    [240, 230, 40],   # link_3
    [60, 200, 60],    # link_4
    [40, 210, 230],   # link_5
    [60, 90, 255],    # link_6 (+ tool)
    [220, 60, 220],   # distractor
], dtype=np.uint8)


def colorize(mask: np.ndarray) -> np.ndarray:
    return PALETTE[np.minimum(mask, len(PALETTE) - 1)]


def sheet(images, masks, captions=(), cols: int = 4, scale: int = 2) -> np.ndarray:
    """Grid of (image | mask) pairs, ``scale`` x nearest-neighbour upsampled, with captions."""
    import cv2

    n = len(images)
    H, W = images[0].shape[:2]
    h, w = H * scale, W * scale
    cap = 16
    rows = (n + cols - 1) // cols
    pad = 6
    out = np.full((rows * (h + cap + pad) + pad, cols * (2 * w + pad) + pad, 3), 255, np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        y, x = pad + r * (h + cap + pad), pad + c * (2 * w + pad)
        img = cv2.resize(images[i], (w, h), interpolation=cv2.INTER_NEAREST)
        msk = cv2.resize(colorize(masks[i]), (w, h), interpolation=cv2.INTER_NEAREST)
        out[y:y + h, x:x + w] = img
        out[y:y + h, x + w:x + 2 * w] = msk
        if i < len(captions):
            cv2.putText(out, captions[i], (x + 2, y + h + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1,
                        cv2.LINE_AA)
    return out


def _caption(index, vis) -> str:
    return f"#{index} vis " + " ".join(f"{v:.1f}" for v in vis)


def from_dataset(root, n: int = 16, seed: int = 0):
    from offline.sim.dataset import SyntheticDataset

    ds = SyntheticDataset(root)
    idx = np.sort(np.random.default_rng(seed).choice(len(ds), size=min(n, len(ds)), replace=False))
    items = [ds[int(i)] for i in idx]
    return ([it["image"] for it in items], [it["mask"] for it in items],
            [_caption(it["index"], it["visibility"]) for it in items])


def rendered(n: int = 16, seed: int = 0, config=None, overrides=None):
    from armpose_ros.paths import data_file
    from offline.sim.datagen import SampleGenerator, prepare, resolve_path
    from offline.sim.randomization import load_config

    cfg = load_config(resolve_path(config) if config else data_file("config", "datagen.yaml"), overrides)
    gen = SampleGenerator(prepare(cfg), seed)
    try:
        idx = np.sort(np.random.default_rng(seed).choice(1_000_000, size=n, replace=False))
        items = [gen.make(int(i)) for i in idx]
    finally:
        gen.close()
    return ([it["image"] for it in items], [it["mask"] for it in items],
            [_caption(it["index"], it["visibility"]) for it in items])


def main(argv=None) -> int:
    import cv2

    ap = argparse.ArgumentParser(prog="python -m offline.sim.contact_sheet", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="reports/contact_sheet.png")
    ap.add_argument("--data", default=None, help="dataset folder (default: render samples now)")
    ap.add_argument("--config", default=None, help="datagen YAML when rendering (default: config/datagen.yaml)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=16)
    ap.add_argument("--scale", type=int, default=2)
    a = ap.parse_args(argv)
    images, masks, caps = from_dataset(a.data, a.count, a.seed) if a.data else rendered(a.count, a.seed, a.config)
    img = sheet(images, masks, caps, scale=a.scale)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out} ({len(images)} samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
