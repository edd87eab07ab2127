#!/bin/sh
# 3D dam break throughput of `sph3d` (wcsph and dfsph) and its DFSPH peers,
# SPlisHSPlasH and salva3d, in one run on the same geometry, lattice and
# time step (not part of CI). The peers take the spacing and the mean dfsph
# time step that `bench_dam3d` printed for it.
#
# Setup, once (from the repository root):
#   cargo build --release --example bench_dam3d
#   (cd benches/salva && cargo build --release)
#   python3 -m venv venv-sph && venv-sph/bin/pip install pysplishsplash
# Run:
#   VENV=venv-sph STEPS=10 sh benches/dam3d_peers.sh 0.0588235 0.0344828
# (spacings 1/17 and 1/29: about 1e4 and 5e4 fluid particles; 1/37 gives
# 1e5). KEYS adds `[method]` keys to ours, `;`-separated (bench_dam3d's
# fourth argument); the like-for-like comparison with the peers' scenes
# (SPlisHSPlasH's default kernel and support, no viscosity in either code):
#   KEYS='h_ratio = 1.0;kernel = "cubic_spline";alpha = 0.0;[params];nu = 0.0'
# Threads: 2 for every code. On Debian the wheel's bundled GL dispatch
# library clashes with the system's, hence the preload; OMP_WAIT_POLICY
# keeps SPlisHSPlasH's idle OpenMP threads from spinning.
set -eu
TARGET=${CARGO_TARGET_DIR:-target}
# The salva peer is a project of its own (benches/salva), with its own
# target folder unless CARGO_TARGET_DIR puts both in one.
SALVA=${CARGO_TARGET_DIR:-benches/salva/target}/release/salva-dam3d
VENV=${VENV:-venv-sph}
STEPS=${STEPS:-10}
KEYS=${KEYS:-}
for dx in "$@"; do
    out=$(RAYON_NUM_THREADS=2 "$TARGET/release/examples/bench_dam3d" "$STEPS" both "$dx" "$KEYS")
    echo "$out"
    dt=$(echo "$out" | sed -n 's/^dfsph .* dt \([0-9.e+-]*\):.*/\1/p')
    LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=2 \
        "$VENV/bin/python" benches/splishsplash_dam3d.py --dx "$dx" --dt "$dt" --steps "$STEPS" 2>&1 |
        grep -E '^(splishsplash|fluid box|Number of boundary particles)'
    RAYON_NUM_THREADS=2 "$SALVA" "$dx" "$dt" "$STEPS"
done
