#!/usr/bin/env python3
"""Benchmark: partiflow's 2D FMM / treecode against FMM2D (Flatiron Institute).

Runs `examples/bench_fmm.rs` (release) on seeded points for each N, which
times direct / treecode / fmm and dumps the points and a direct reference at
1000 check targets, then times FMM2D's `cfmm2d` (Cauchy sum sum_j c_j/(z-z_j),
pg=2) on the same points, in the same run, and prints one table.

FMM2D computes the singular sum; ours the Gaussian-blob sum. With
`--sigma-scale 1e-6` (sigma = 1e-6/sqrt(N), far below the particle spacing)
the blob sum equals the singular sum to round-off on these random points, so
both are checked against the same reference. With the default sigma-scale 1
(sigma = spacing, the vortex-method case) FMM2D's error is against the
singular direct sum it computes (the blob correction is not negligible then)
-- we report it but only the singular run is an apples-to-apples comparison.

    pip install fmm2dpy "numpy<2"
    OMP_NUM_THREADS=2 RAYON_NUM_THREADS=2 python3 benches/fmm2d_compare.py --ns 1e3,1e4,1e5,1e6 --sigma-scale 1e-6

Not a CI test.
"""
import argparse
import json
import os
import subprocess
import tempfile
import time

import numpy as np


def fmm2d_velocity(fmm2d, x, y, g, eps):
    src = np.ascontiguousarray(np.vstack([x, y]))
    out = fmm2d.cfmm2d(eps=eps, sources=src, charges=g.astype(np.complex128), pg=2)
    f = out.grad  # sum_j g_j / (z - z_j)
    # u - i v = -i f / (2 pi)  =>  u = Im f / 2pi, v = Re f / 2pi
    return f.imag / (2 * np.pi), f.real / (2 * np.pi)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default="1e3,1e4,1e5,1e6")
    ap.add_argument("--sigma-scale", default="1e-6")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--tols", default="1e-3,1e-6,1e-9")
    ap.add_argument("--methods", default="direct,fmm,treecode")
    ap.add_argument("--dist", default="uniform")
    args = ap.parse_args()
    for k, val in (("OMP_NUM_THREADS", "2"), ("OMP_WAIT_POLICY", "passive"), ("RAYON_NUM_THREADS", "2")):
        os.environ.setdefault(k, val)
    import fmm2dpy as fmm2d

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run(["cargo", "build", "--release", "--example", "bench_fmm"], cwd=root, check=True)
    exe = os.path.join(root, "target", "release", "examples", "bench_fmm")
    env = dict(os.environ)
    env.setdefault("RAYON_NUM_THREADS", "2")
    env.setdefault("OMP_NUM_THREADS", "2")
    # Spinning OpenMP workers collapse on a shared (oversubscribed) machine.
    env.setdefault("OMP_WAIT_POLICY", "passive")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(float(s)) for s in args.ns.split(",")]:
            load0 = os.getloadavg()[0]
            res = subprocess.run(
                [exe, "--n", str(n), "--dump", tmp, "--reps", str(args.reps), "--sigma-scale", args.sigma_scale,
                 "--tols", args.tols, "--methods", args.methods, "--dist", args.dist],
                env=env, check=True, capture_output=True, text=True)
            for line in res.stdout.splitlines():
                r = json.loads(line)
                rows.append(r)
            pts = np.fromfile(os.path.join(tmp, f"points_{n}.bin"), dtype="<f8").reshape(3, n)
            ref = np.fromfile(os.path.join(tmp, f"ref_{n}.bin"), dtype="<f8").reshape(-1, 3)
            idx = ref[:, 0].astype(np.int64)
            for eps in [float(t) for t in args.tols.split(",")]:
                best = np.inf
                for _ in range(args.reps):
                    t0 = time.perf_counter()
                    u, v = fmm2d_velocity(fmm2d, pts[0], pts[1], pts[2], eps)
                    best = min(best, time.perf_counter() - t0)
                e2 = (u[idx] - ref[:, 1]) ** 2 + (v[idx] - ref[:, 2]) ** 2
                m2 = ref[:, 1] ** 2 + ref[:, 2] ** 2
                rows.append({"n": n, "method": "fmm2d", "tol": eps, "time_s": best,
                             "l2": float(np.sqrt(e2.sum() / m2.sum())),
                             "linf": float(np.sqrt(e2.max() / m2.max())), "order": 0, "threads": env["OMP_NUM_THREADS"]})
            print(f"# N={n}: load average {load0:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)
    print(f"sigma = {args.sigma_scale}/sqrt(N); RAYON_NUM_THREADS={env['RAYON_NUM_THREADS']} OMP_NUM_THREADS={env['OMP_NUM_THREADS']} OMP_WAIT_POLICY={env['OMP_WAIT_POLICY']}")
    print(f"{'N':>8} {'method':>9} {'tol':>7} {'time [s]':>10} {'L2 err':>9} {'max err':>9} {'p':>3} {'vs fmm2d':>9}")
    f2 = {(r["n"], r["tol"]): r["time_s"] for r in rows if r["method"] == "fmm2d"}
    for r in rows:
        ratio = f2.get((r["n"], r["tol"]))
        rs = f"{r['time_s'] / ratio:9.2f}" if ratio and r["method"] != "direct" else ""
        print(f"{r['n']:>8} {r['method']:>9} {r['tol']:>7.0e} {r['time_s']:>10.4f} {r['l2']:>9.1e} {r['linf']:>9.1e} {r.get('order', 0):>3} {rs}")


if __name__ == "__main__":
    main()
