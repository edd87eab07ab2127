#!/usr/bin/env python3
"""Reinitialisation against scikit-fmm (out of CI).

Run `cargo run --release --example reinit_bench` first (it writes
/tmp/ls_<case>_<method>.bin), then `python3 benches/skfmm_compare.py`.
Times scikit-fmm's full-grid and narrow-band fast marching on the same
inputs (best of 5) and compares the distances in the band with ours.
"""
import os
import time

import numpy as np
import skfmm

BAND = 6.0
OUT = os.environ.get("OUT_DIR", "/tmp")


def field(n, three):
    h = 1.0 / (n - 1)
    x = np.arange(n) * h
    if three:
        z, y, xx = np.meshgrid(x - 0.5, x, x, indexing="ij")
    else:
        y, xx = np.meshgrid(x, x, indexing="ij")
        z = 0.0
    q = (xx - 0.52) ** 2 + (y - 0.47) ** 2 + z ** 2
    exact = np.sqrt(q) - 0.3
    return h, (q - 0.09) / 0.6 * (1.0 + xx), exact


def best(f, k=5):
    t = []
    for _ in range(k):
        s = time.perf_counter()
        r = f()
        t.append(time.perf_counter() - s)
    return min(t), r


for name, n, three in [("256sq", 256, False), ("1024sq", 1024, False), ("128cube", 128, True)]:
    h, phi, exact = field(n, three)
    t_full, d_full = best(lambda: skfmm.distance(phi, dx=h))
    t_nb, d_nb = best(lambda: skfmm.distance(phi, dx=h, narrow=BAND * h))
    band = np.abs(exact) < (BAND - 2) * h
    print(f"{name}: scikit-fmm full {t_full:.4f} s, narrow ({BAND:g} h) {t_nb:.4f} s;"
          f" max |d - exact| in band: full {np.max(np.abs(d_full - exact)[band]) / h:.3f} h,"
          f" narrow {np.max(np.abs(np.asarray(d_nb) - exact)[band]) / h:.3f} h")
    for method in ["fast_marching", "fast_sweeping"]:
        path = f"{OUT}/ls_{name}_{method}.bin"
        if not os.path.exists(path):
            continue
        ours = np.fromfile(path, dtype="<f8").reshape(phi.shape)
        print(f"  ours ({method}): max |d - exact| in band {np.max(np.abs(ours - exact)[band]) / h:.3f} h,"
              f" max |ours - skfmm| in band {np.max(np.abs(ours - d_full)[band]) / h:.2e} h")
