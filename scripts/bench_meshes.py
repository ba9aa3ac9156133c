#!/usr/bin/env python3
"""Mesh object sets for `tap bench env --objects DIR` where the reference's datasets are not at
hand: each set is a folder of OBJ meshes (metres) and the `manifest.csv` (`file,label,split`) that
tap reads as a user's own objects.

  digits DIR [COUNT]  MNIST training digits (the IDX files `scripts/setup.sh` puts under
                      .deps/data/mnist) as height-field surfaces: the image upsampled 2x, 5 mm at
                      full ink, in an 8 cm frame; 56 x 56 samples, 6,050 triangles a digit, about
                      what a mnist3d mesh has. Labels are the digits', split `train`.
  scenes DIR [COUNT]  Starstruck scenes laid out by the rules of tap's procedural scenes
                      (`actor/src/env/starstruck.rs`): 1-3 five-pointed stars (radii 10 and 5 mm)
                      and 0-5 distractors (a box of side sqrt(2) x 10 mm or a 24-sided cylinder of
                      radius 10 mm), all closed 5 mm prisms with a uniform yaw, centres uniform in
                      the padded plate and more than 20 mm apart; label = stars - 1, every scene
                      in both splits.

Only numpy is needed (`.deps/py/bin/python` has it). Seeded: the same command writes the same set.
"""

import csv
import gzip
import math
import pathlib
import struct
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent


def read_idx(path):
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rb") as f:
        magic = struct.unpack(">I", f.read(4))[0]
        dims = [struct.unpack(">I", f.read(4))[0] for _ in range(magic & 0xFF)]
        return np.frombuffer(f.read(), dtype=np.uint8).reshape(dims)


def mnist_file(stem):
    folder = ROOT / ".deps" / "data" / "mnist"
    for name in (stem, stem + ".gz"):
        if (folder / name).exists():
            return folder / name
    sys.exit(f"bench_meshes: no {stem} under {folder}: run scripts/setup.sh first")


def write_obj(path, vertices, faces):
    with open(path, "w") as f:
        f.writelines(f"v {x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in vertices)
        f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


def digit_mesh(image, frame_m=0.08, height_m=0.005):
    """The 28 x 28 image upsampled 2x (bilinear) as a surface z = height x ink, centred."""
    img = image.astype(np.float64) / 255.0
    n = 2 * img.shape[0]
    src = (np.arange(n) + 0.5) / 2.0 - 0.5
    i0 = np.clip(np.floor(src).astype(int), 0, img.shape[0] - 2)
    t = np.clip(src - i0, 0.0, 1.0)
    rows = img[i0] * (1 - t)[:, None] + img[i0 + 1] * t[:, None]
    up = rows[:, i0] * (1 - t)[None, :] + rows[:, i0 + 1] * t[None, :]
    coords = (np.arange(n) - (n - 1) / 2.0) * frame_m / n
    vertices = [(coords[c], -coords[r], height_m * up[r, c]) for r in range(n) for c in range(n)]
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [(a, d, b), (b, d, e)]
    return vertices, faces


def prism(outline, height_m):
    """A closed prism over a convex-from-its-centre outline (x, y): sides, top and bottom fans."""
    k = len(outline)
    vertices = [(x, y, 0.0) for x, y in outline] + [(x, y, height_m) for x, y in outline]
    cx, cy = np.mean(outline, axis=0)
    vertices += [(cx, cy, 0.0), (cx, cy, height_m)]
    bottom, top = 2 * k, 2 * k + 1
    faces = []
    for i in range(k):
        j = (i + 1) % k
        faces += [(i, j, k + j), (i, k + j, k + i), (top, k + i, k + j), (bottom, j, i)]
    return vertices, faces


def star(radii=(0.010, 0.005)):
    return [
        (radii[i % 2] * math.cos(math.pi * i / 5), radii[i % 2] * math.sin(math.pi * i / 5))
        for i in range(10)
    ]


def square(side=math.sqrt(2) * 0.010):
    h = side / 2
    return [(-h, -h), (h, -h), (h, h), (-h, h)]


def circle(radius=0.010, sides=24):
    return [
        (radius * math.cos(2 * math.pi * i / sides), radius * math.sin(2 * math.pi * i / sides))
        for i in range(sides)
    ]


def scene(rng, cell=0.12, padding=(0.0215, 0.0195), spacing=0.020, height=0.005):
    """One scene: (label, vertices, faces), by the procedural scenes' rules."""
    half = [(cell - p - 0.020) / 2 for p in padding]
    while True:
        stars = int(rng.integers(1, 4))
        shapes = ["star"] * stars + [
            ("box", "cylinder")[int(rng.integers(0, 2))] for _ in range(int(rng.integers(0, 6)))
        ]
        centres = []
        for _ in shapes:
            for _ in range(100):
                c = (rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1]))
                if all(math.dist(c, o) > spacing for o in centres):
                    centres.append(c)
                    break
            else:
                break
        if len(centres) == len(shapes):
            break
    vertices, faces = [], []
    for shape, (x, y) in zip(shapes, centres):
        outline = {"star": star, "box": square, "cylinder": circle}[shape]()
        yaw = rng.uniform(-math.pi, math.pi)
        cs, sn = math.cos(yaw), math.sin(yaw)
        placed = [(x + cs * px - sn * py, y + sn * px + cs * py) for px, py in outline]
        v, f = prism(placed, height)
        base = len(vertices)
        vertices += v
        faces += [(a + base, b + base, c + base) for a, b, c in f]
    return stars - 1, vertices, faces


def main():
    if len(sys.argv) < 3 or sys.argv[1] not in ("digits", "scenes"):
        sys.exit(__doc__)
    kind, out = sys.argv[1], pathlib.Path(sys.argv[2])
    count = int(sys.argv[3]) if len(sys.argv) > 3 else (500 if kind == "digits" else 50)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    if kind == "digits":
        images = read_idx(mnist_file("train-images.idx3-ubyte"))
        labels = read_idx(mnist_file("train-labels.idx1-ubyte"))
        for i in range(count):
            name = f"digit{i:05}.obj"
            write_obj(out / name, *digit_mesh(images[i]))
            rows.append((name, int(labels[i]), "train"))
    else:
        rng = np.random.default_rng(0)
        for i in range(count):
            label, vertices, faces = scene(rng)
            name = f"scene{i:05}.obj"
            write_obj(out / name, vertices, faces)
            rows.append((name, label, ""))
    with open(out / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "label", "split"])
        w.writerows(rows)
    print(f"bench_meshes: {count} {kind} in {out}")


if __name__ == "__main__":
    main()
