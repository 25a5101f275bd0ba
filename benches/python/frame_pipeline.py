#!/usr/bin/env python3
"""The frame-pipeline benchmark done the way Monodepth2 users do it: Pillow + torchvision.

Times the same folder and the same work as scipad's Rust bench
(crates/scipad-data/benches/frame_pipeline.rs), one thread:

  1. read + decode:  pil.open(path).convert('RGB')   (Monodepth2's pil_loader; the file is
                     opened and read inside, as there)
  2. resize:         img.resize((640, 192), Image.LANCZOS)
  3. augment:        horizontal flip of the resized frame, then
                     transforms.ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2,
                     hue=0.1) on every frame (fresh factors and order each call)
  4. to_tensor:      transforms.ToTensor() of the plain and of the jittered frame

Usage: frame_pipeline.py DIR [--passes P] [--json FILE]
DIR holds png/*.png and jpg/*.jpg (written by `frame_pipeline write DIR`).
Needs only Python 3, torch, torchvision and Pillow.
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import torch  # noqa: E402
import PIL  # noqa: E402
from PIL import Image  # noqa: E402
import torchvision  # noqa: E402
from torchvision import transforms  # noqa: E402

OUT_W, OUT_H = 640, 192
LANCZOS = Image.Resampling.LANCZOS if hasattr(Image, "Resampling") else Image.LANCZOS
FLIP = Image.Transpose.FLIP_LEFT_RIGHT if hasattr(Image, "Transpose") else Image.FLIP_LEFT_RIGHT


def one_pass(files, jitter, to_tensor, stages, sink):
    for path in files:
        t0 = time.perf_counter()
        with open(path, "rb") as f:  # Monodepth2's pil_loader
            with Image.open(f) as img:
                img = img.convert("RGB")
        t1 = time.perf_counter()
        resized = img.resize((OUT_W, OUT_H), LANCZOS)
        t2 = time.perf_counter()
        plain = resized.transpose(FLIP)
        aug = jitter(plain)
        t3 = time.perf_counter()
        a = to_tensor(plain)
        b = to_tensor(aug)
        t4 = time.perf_counter()
        sink[0] += float(a[0, 0, 0]) + float(b[1, 1, 1])
        stages["read+decode"] += t1 - t0
        stages["resize"] += t2 - t1
        stages["augment"] += t3 - t2
        stages["to_tensor"] += t4 - t3


def time_format(root, name, passes):
    folder = os.path.join(root, name)
    files = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.endswith("." + name))
    if not files:
        sys.exit(f"{folder}: no .{name} files (run `frame_pipeline write {root}` first)")
    jitter = transforms.ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1)
    to_tensor = transforms.ToTensor()
    sink = [0.0]
    warm = {"read+decode": 0.0, "resize": 0.0, "augment": 0.0, "to_tensor": 0.0}
    one_pass(files, jitter, to_tensor, warm, sink)  # warm-up: page cache, imports, allocator
    stages = {k: 0.0 for k in warm}
    start = time.perf_counter()
    for _ in range(passes):
        one_pass(files, jitter, to_tensor, stages, sink)
    wall = time.perf_counter() - start
    frames = len(files) * passes
    kb = sum(os.path.getsize(f) for f in files) / len(files) / 1024
    return {
        "frames": frames,
        "mean_file_kb": round(kb, 1),
        "seconds": wall,
        "frames_per_s": frames / wall,
        "ms_per_frame": dict(
            {"total": 1e3 * sum(stages.values()) / frames},
            **{k: 1e3 * v / frames for k, v in stages.items()},
        ),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(7)
    results = {name: time_format(args.dir, name, max(1, args.passes)) for name in ("png", "jpg")}
    out = {
        "impl": "python (Pillow + torchvision)",
        "threads": torch.get_num_threads(),
        "versions": {
            "python": sys.version.split()[0],
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "pillow": PIL.__version__,
        },
        "src_dir": os.path.abspath(args.dir),
        "dst": [OUT_H, OUT_W],
        "passes": args.passes,
        "formats": results,
    }
    print(f"Pillow + torchvision, torch threads = {out['threads']}, {out['versions']}")
    print("| format | frames | file KB | frames/s | ms/frame | read+decode | resize | augment | to_tensor |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in results.items():
        m = r["ms_per_frame"]
        print(
            f"| {name} | {r['frames']} | {r['mean_file_kb']:.0f} | {r['frames_per_s']:.1f} | "
            f"{1e3 * r['seconds'] / r['frames']:.2f} | {m['read+decode']:.2f} | {m['resize']:.2f} | "
            f"{m['augment']:.2f} | {m['to_tensor']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
