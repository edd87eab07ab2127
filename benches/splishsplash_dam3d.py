"""3D dam break throughput of SPlisHSPlasH's DFSPH, the peer of
`examples/bench_dam3d.rs` (not part of CI).

Same geometry as the `dam_break` preset of `sph3d`: a water column of
1 x 2 x 1 m at the left wall of a 5 x 3 x 1 m tank (open top), particle
spacing `dx` (particle radius dx / 2), rest density 1000, gravity 9.81,
DFSPH with the same density tolerance (0.05 %, SPlisHSPlasH's `maxError`
is in percent), divergence tolerance 0.1 %, and a fixed time step `dt` (so
that both codes do the work of the same step; pass the mean time step of
`bench_dam3d`). Walls: Akinci et al. (2012) boundary particles sampled on
faces half a spacing outside the tank, where `sph3d`'s first layer of wall
particles is (`--boundary 0`, default), or Bender et al.'s (2019) volume
maps of the tank itself (`--boundary 2`).

Prints the fluid's bounding box after the first step (particles that
crossed a wall show outside [0, 5] x [0, 3] x [0, 1]), the fluid particle
count, the mean solver iterations and fluid particle-steps per second by
wall clock and by CPU time (of the whole process, all threads).
SPlisHSPlasH itself prints the number of boundary particles.

Run (2 threads):

    python3 -m venv venv-sph && venv-sph/bin/pip install pysplishsplash
    LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 OMP_WAIT_POLICY=PASSIVE \
    OMP_NUM_THREADS=2 venv-sph/bin/python benches/splishsplash_dam3d.py \
        --dx 0.0588 --dt 0.002 --steps 20

(on Debian the wheel's bundled GL dispatch library clashes with the
system's, hence the preload; a busy-waiting OpenMP runtime would steal the
cores from the process it is compared with, hence the passive wait).
"""

import argparse
import os
import time

import pysplishsplash as sph
from splishsplash_common import models_dir, simulator


def scene(dx, dt, boundary, models, viscosity):
    r = 0.5 * dx
    return {
        "Configuration": {
            "particleRadius": r,
            "numberOfStepsPerRenderUpdate": 1,
            "simulationMethod": 4,
            "gravitation": [0, -9.81, 0],
            "cflMethod": 0,
            "timeStepSize": dt,
            "cflMaxTimeStepSize": dt,
            "boundaryHandlingMethod": boundary,
            "enableZSort": True,
            "DFSPH": {
                "minIterations": 2,
                "maxIterations": 100,
                "maxError": 0.05,
                "maxIterationsV": 100,
                "maxErrorV": 0.1,
                "enableDivergenceSolver": True,
            },
        },
        "Materials": [
            {
                "id": "Fluid",
                "density0": 1000,
                # 0: none; 1: the standard (explicit) kinematic viscosity,
                # on the fluid and the boundary alike.
                "viscosityMethod": 1 if viscosity > 0 else 0,
                "viscosity": viscosity,
                "viscosityBoundary": viscosity,
            }
        ],
        "RigidBodies": [
            {
                "geometryFile": os.path.join(models, "UnitBox.obj"),
                # Akinci's samples lie on the mesh: put its faces where the
                # first layer of `sph3d`'s wall particles is (dx / 2
                # outside the tank), one lattice spacing from the fluid.
                "translation": [2.5, 1.5 + 0.5 * dx, 0.5] if boundary == 0 else [2.5, 1.5, 0.5],
                "rotationAxis": [1, 0, 0],
                "rotationAngle": 0,
                "scale": [5.0 + dx, 3.0 + dx, 1.0 + dx] if boundary == 0 else [5.0, 3.0, 1.0],
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                "mapResolution": [40, 30, 20],
            }
        ],
        # A regular block places round(extent / dx) - 1 particles per axis
        # from start + dx: this one puts the lattice of `sph3d` (round(1 /
        # dx), round(2 / dx), round(1 / dx) particles from dx / 2).
        "FluidBlocks": [
            {
                "denseMode": 0,
                "start": [-0.5 * dx] * 3,
                "end": [(round(k / dx) + 0.5) * dx for k in (1.0, 2.0, 1.0)],
            }
        ],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dx", type=float, required=True)
    ap.add_argument("--dt", type=float, required=True)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--boundary", type=int, default=0)
    # Kinematic viscosity (m^2/s) of SPlisHSPlasH's standard viscosity
    # (Ihmsen et al. 2014), 0 for none; the like-for-like peer of `sph3d`
    # with `alpha = 0` and `[params] nu` the same.
    ap.add_argument("--viscosity", type=float, default=0.0)
    args = ap.parse_args()

    models = models_dir()
    base = simulator(scene(args.dx, args.dt, args.boundary, models, args.viscosity), "dam3d")
    # `run` initialises the simulation and steps it to STOP_AT; the
    # callback after each step records the clocks and the iterations.
    total = args.warmup + args.steps
    base.setValueFloat(base.STOP_AT, (total + 0.5) * args.dt)
    marks = []
    info = {}

    def after_step():
        sim = sph.Simulation.getCurrent()
        ts = sim.getTimeStep()
        if not info:
            fm = sim.getFluidModel(0)
            info["n"] = fm.numActiveParticles()
            xs = [fm.getPosition(i) for i in range(info["n"])]
            info["lo"] = [min(x[k] for x in xs) for k in range(3)]
            info["hi"] = [max(x[k] for x in xs) for k in range(3)]
        marks.append(
            (
                time.perf_counter(),
                time.process_time(),
                ts.getValueInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS),
                ts.getValueInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS_V),
                sph.TimeManager.getCurrent().getTime(),
            )
        )

    base.setTimeStepCB(after_step)
    base.run()
    if len(marks) < total:
        raise SystemExit(f"only {len(marks)} steps ran")
    (t0, c0, _, _, _), (t1, c1, _, _, time_end) = marks[args.warmup - 1], marks[total - 1]
    timed = marks[args.warmup:total]
    iters = sum(m[2] for m in timed) / len(timed)
    iters_v = sum(m[3] for m in timed) / len(timed)
    n, steps = info["n"], total - args.warmup
    wall, cpu = t1 - t0, c1 - c0
    lo = ", ".join(f"{x:.4f}" for x in info["lo"])
    hi = ", ".join(f"{x:.4f}" for x in info["hi"])
    print(f"fluid box after the first step: [{lo}] to [{hi}]")
    print(
        f"splishsplash dfsph fluid {n} dt {args.dt:.3e} t {time_end:.3f}: "
        f"iterations {iters:.1f} + {iters_v:.1f} per step; "
        f"{n * steps / wall:.3e} fluid particle-steps/s wall, "
        f"{n * steps / cpu:.3e} per CPU-second ({cpu / wall:.2f} cores busy)"
    )


if __name__ == "__main__":
    main()
