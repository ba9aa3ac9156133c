"""Renders reference images with the real `taxim` 1.4.1 package (JAX backend, as tactile-mnist
uses it) for actor/tests/taxim_reference.rs.

    .deps/py/bin/pip install jax==0.4.38 jaxlib==0.4.38 scipy taxim==1.4.1
    .deps/py/bin/python scripts/taxim_golden.py actor/tests/fixtures/taxim

Writes, per case, the height map (`<case>_hm.npy`, mm), taxim's gradient magnitude of the
deformed gel (`<case>_mag.npy`, rad) and its output with and without shadows
(`<case>_shadow.npy`, `<case>_plain.npy`, rows x columns x 3 float32).
Not run by the tests or CI (it needs JAX); the fixtures it wrote are committed.
"""
import sys
from pathlib import Path

import numpy as np
from taxim import CALIB_GELSIGHT_MINI
from taxim.taxim_jax import TaximJax


def sphere(h, w, radius, depth):
    px, py = 18.88 / w, 14.16 / h
    x = (np.arange(w) + 0.5 - w / 2) * px
    y = (np.arange(h) + 0.5 - h / 2) * py
    d2 = x[None, :] ** 2 + y[:, None] ** 2
    inside = d2 < radius**2
    return np.where(inside, radius - np.sqrt(np.where(inside, radius**2 - d2, 0)) - depth, radius - depth + 1.0)


def box_edge(h, w):
    # A box 3 mm tall pressed 2.125 mm (the touch model's convention: 1000 * depth - 4.25), its
    # edge at 20 degrees across the footprint. Not axis-aligned on purpose: along an exact
    # row or column one gradient component is exactly zero here but FFT rounding noise in the
    # reference, which flips the direction between +pi and -pi (two different table bins).
    px, py = 18.88 / w, 14.16 / h
    x = (np.arange(w) + 0.5 - w / 2) * px
    y = (np.arange(h) + 0.5 - h / 2) * py
    on_box = np.cos(np.pi / 9) * x[None, :] + np.sin(np.pi / 9) * y[:, None] < 1.0
    return np.where(on_box, 2.125 - 4.25, 3.0 + 2.125 - 4.25)


def ridge(h, w):
    # A smooth ridge at 30 degrees, pressed 1.5 mm.
    px, py = 18.88 / w, 14.16 / h
    x = (np.arange(w) + 0.5 - w / 2) * px
    y = (np.arange(h) + 0.5 - h / 2) * py
    d = np.cos(np.pi / 6) * x[None, :] + np.sin(np.pi / 6) * y[:, None]
    return 0.4 * d**2 - 1.5


cases = {
    "flat64": np.full((64, 64), 1.0),
    "sphere64": sphere(64, 64, 4.0, 1.0),
    "box64": box_edge(64, 64),
    "ridge64": ridge(64, 64),
    "sphere240x320": sphere(240, 320, 4.0, 1.0),
}

if __name__ == "__main__":
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    taxim = TaximJax(calib_folder=CALIB_GELSIGHT_MINI, params={"simulator": {"contact_scale": 0.6}})
    for name, hm in cases.items():
        hm = hm.astype(np.float32)
        np.save(out / f"{name}_hm.npy", hm)
        deformed, _ = taxim._TaximJax__compute_gel_pad_deformation(hm)
        mag, _ = taxim._TaximJax__generate_normals(-deformed / taxim.sensor_params.pixmm)
        np.save(out / f"{name}_mag.npy", np.asarray(mag, dtype=np.float32))
        for shadow in (True, False):
            img = np.asarray(taxim.render(hm, with_shadow=shadow), dtype=np.float32)
            np.save(out / f"{name}_{'shadow' if shadow else 'plain'}.npy", img)
        print(name, hm.shape, "ok", file=sys.stderr)
