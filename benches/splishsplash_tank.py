"""Hydrostatic tank at rest in SPlisHSPlasH's DFSPH (2D): how still the
peer code keeps a tank of water (not part of CI).

A block of water 1 m wide and H = 1 m deep fills the bottom of a 2D tank
1 m wide and 2 m high (SPlisHSPlasH's `sim2D` mode: particles in the plane
z = 0; the wheel then uses its 2D cubic spline kernel with support radius
4 r = 2 dx), particle spacing `--dx` (particle radius dx / 2; a lattice of
round(1 / dx) x round(1 / dx) particles from dx / 2), rest density 1000,
gravity 9.81, DFSPH with density tolerance `--max-error` percent (default
0.01 %, i.e. 1e-4) and divergence tolerance 0.1 %, as in
`splishsplash_dam3d.py`. Walls: Akinci et al. (2012) boundary particles (one
layer, SPlisHSPlasH's 2D sampling of the box's edges) on faces half a
spacing outside the fluid lattice, one spacing from the outermost fluid
particles, plus `--wall-gap` spacings.

With the default wall distance the first fluid row and column next to a wall
start 7 % (corners 12 %) above rest density and the inner lattice 0.09 %
above (the script prints these densities), so DFSPH's first step throws the
water about. `--wall-gap 0.115 --lattice-scale 1.00043` starts it close to
rest instead: the walls sit 0.115 dx further out and the initial lattice is
stretched by 1.00043 about the middle of the tank's bottom (after the first
step the script moves the initial positions and resets the simulation;
SPlisHSPlasH's density uses a fixed particle volume (2 r)^2, so the mass
cannot do this), which puts the inner, bottom-row and side-column densities
within 0.2 % of rest at dx = 0.05 (side columns 0.33 % above at
dx = 0.025).

Time step: SPlisHSPlasH's standard CFL (`--cfl-factor`, default 0.5, at
most `--dt-max`, default 0.005 s, starting from 0.001 s), or fixed with
`--dt`. Viscosity: SPlisHSPlasH's default for a material (`--visc default`;
in 2.19 that is its "standard" viscosity with coefficient 0.01 m^2/s, 0 at
the walls), none (`--visc none`), or the standard viscosity with a given
coefficient (`--visc 0.001`). Z-sort is off (it reorders the particles but
not their initial positions).

Prints the settings SPlisHSPlasH ends up with (kernel, support radius,
boundary, time step, viscosity, tolerances) and the initial densities, then
every `--every` seconds of simulated time: the fluid's largest and mean
particle speed in units of sqrt(g H), the mean of (rho - rho0) / rho0 over
all particles and of max(rho - rho0, 0) / rho0 (what DFSPH's tolerance
bounds; densities as computed at the start of the last step), the mean time
step (TimeManager's step size read after each step) and pressure and divergence solver iterations since the line before,
the mean drop of all particles (y0 - y, in dx) and the drop of the free
surface (mean height of the round(1 / dx) highest particles, against the
initial top row).

Run (2 threads):

    python3 -m venv venv-sph && venv-sph/bin/pip install pysplishsplash numpy
    LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 OMP_WAIT_POLICY=PASSIVE \
    OMP_NUM_THREADS=2 venv-sph/bin/python benches/splishsplash_tank.py \
        --dx 0.05 --t-end 4 --visc default

(on Debian the wheel's bundled GL dispatch library clashes with the
system's, hence the preload; see `splishsplash_dam3d.py`). A run of 400
particles to t = 4 s takes about 10 s.
"""

import argparse
import math
import os

import numpy as np
import pysplishsplash as sph
from splishsplash_common import models_dir, simulator

G = 9.81
H = 1.0
W = 1.0
TANK_H = 2.0


def scene(args, models):
    dx = args.dx
    r = 0.5 * dx
    cfg = {
        "particleRadius": r,
        "sim2D": True,
        "numberOfStepsPerRenderUpdate": 1,
        "simulationMethod": 4,
        "gravitation": [0, -G, 0],
        "boundaryHandlingMethod": 0,
        # No z-sort: it reorders the particles but not their initial positions.
        "enableZSort": False,
        "DFSPH": {
            "minIterations": 2,
            "maxIterations": 1000,
            "maxError": args.max_error,
            "maxIterationsV": 1000,
            "maxErrorV": 0.1,
            "enableDivergenceSolver": True,
        },
    }
    if args.dt > 0:
        cfg.update({"cflMethod": 0, "timeStepSize": args.dt, "cflMaxTimeStepSize": args.dt})
    else:
        cfg.update(
            {
                "cflMethod": 1,
                "cflFactor": args.cfl_factor,
                "timeStepSize": min(1e-3, args.dt_max),
                "cflMaxTimeStepSize": args.dt_max,
            }
        )
    material = {"id": "Fluid", "density0": 1000}
    if args.visc == "none":
        material["viscosityMethod"] = 0
    elif args.visc != "default":
        material.update({"viscosityMethod": 1, "Standard viscosity": {"viscosity": float(args.visc)}})
    # Akinci's samples lie on the mesh: put its faces half a spacing (plus
    # the extra gap) outside the tank [0, W] x [0, TANK_H], one lattice
    # spacing from the outermost fluid particles.
    g = (0.5 + args.wall_gap) * dx
    translation = [0.5 * W, 0.5 * TANK_H, 0.0]
    scale = [W + 2 * g, TANK_H + 2 * g, 1.0]
    return {
        "Configuration": cfg,
        "Materials": [material],
        "RigidBodies": [
            {
                "geometryFile": os.path.join(models, "UnitBox.obj"),
                "translation": translation,
                "rotationAxis": [1, 0, 0],
                "rotationAngle": 0,
                "scale": scale,
                "isDynamic": False,
                "isWall": True,
            }
        ],
        # A regular block places round(extent / dx) - 1 particles per axis
        # from start + dx: this one puts round(W / dx) x round(H / dx)
        # particles from dx / 2 (z = 0 in 2D).
        "FluidBlocks": [
            {
                "denseMode": 0,
                "start": [-0.5 * dx, -0.5 * dx, -0.5],
                "end": [(round(W / dx) + 0.5) * dx, (round(H / dx) + 0.5) * dx, 0.5],
            }
        ],
    }


def enum_name(obj, value, prefix):
    names = [k for k in dir(obj) if k.startswith(prefix) and getattr(obj, k) == value]
    return names[0][len(prefix):] if names else str(value)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dx", type=float, default=0.05)
    ap.add_argument("--t-end", type=float, default=4.0)
    ap.add_argument("--every", type=float, default=0.25)
    ap.add_argument("--visc", default="default", help="default, none, or a standard viscosity coefficient (m^2/s)")
    ap.add_argument("--max-error", type=float, default=0.01, help="density tolerance, percent")
    ap.add_argument("--dt", type=float, default=0.0, help="fixed time step; 0: CFL")
    ap.add_argument("--dt-max", type=float, default=0.005)
    ap.add_argument("--cfl-factor", type=float, default=0.5)
    ap.add_argument("--lattice-scale", type=float, default=1.0, help="initial lattice spacing, in dx")
    ap.add_argument("--wall-gap", type=float, default=0.0, help="extra wall distance, in dx (Akinci only)")
    args = ap.parse_args()

    models = models_dir()
    base = simulator(scene(args, models), "tank")
    base.setValueFloat(base.STOP_AT, args.t_end + 1e-6)
    u = math.sqrt(G * H)
    st = {"next": 0.0, "steps": 0, "dt": 0.0, "it": 0, "itv": 0}

    def fluid_state(fm):
        n = fm.numActiveParticles()
        x = np.array([fm.getPosition(i) for i in range(n)])
        v = np.array([fm.getVelocity(i) for i in range(n)])
        rho = np.array([fm.getDensity(i) for i in range(n)])
        return x, v, rho

    def header(sim, fm):
        x, _, rho = fluid_state(fm)
        st["x0"] = x0 = np.array([fm.getPosition0(i) for i in range(len(x))])
        y0 = x0[:, 1]
        st["ntop"] = int(round(W / args.dx))
        st["top0"] = np.sort(y0)[-st["ntop"]:].mean()
        st["top"] = y0 > y0.max() - 0.25 * args.dx
        st["bottom"] = y0 < y0.min() + 0.25 * args.dx
        side = (x0[:, 0] < x0[:, 0].min() + 0.25 * args.dx) | (x0[:, 0] > x0[:, 0].max() - 0.25 * args.dx)
        inner = ~(st["top"] | st["bottom"] | side)
        # The densities of the first step are those of the initial lattice.
        r0 = rho / 1000.0
        print(
            f"initial density / rho0: inner {r0[inner].mean():.4f}, bottom row {r0[st['bottom'] & ~side].mean():.4f}, "
            f"side columns {r0[side & ~st['bottom'] & ~st['top']].mean():.4f}, "
            f"bottom corners {r0[side & st['bottom']].mean():.4f}, top row {r0[st['top'] & ~side].mean():.4f}"
        )
        ts = sim.getTimeStep()
        kernel = enum_name(sim, sim.getValueInt(sim.KERNEL_METHOD), "ENUM_KERNEL_")
        grad = enum_name(sim, sim.getValueInt(sim.GRAD_KERNEL_METHOD), "ENUM_GRADKERNEL_")
        h = sim.getSupportRadius()
        vm = fm.getViscosityMethod()
        vnames = fm.getEnumValues(fm.VISCOSITY_METHOD)
        vname = next((e.name for e in vnames if e.id == vm), str(vm)) if vnames else str(vm)
        vb = fm.getViscosityBase()
        vpar = ""
        if vb is not None:
            vpar = (
                f", coefficient {vb.getValueFloat(sph.Viscosity_Standard.VISCOSITY_COEFFICIENT):.4g}"
                f" (boundary {vb.getValueFloat(sph.Viscosity_Standard.VISCOSITY_COEFFICIENT_BOUNDARY):.4g})"
                if vm == 1
                else ""
            )
        bnd = sim.getValueInt(sim.BOUNDARY_HANDLING_METHOD)
        cfl = sim.getValueInt(sim.CFL_METHOD)
        print(
            f"2D {sim.getValueBool(sim.SIM_2D)}; fluid {len(x)} particles, "
            f"x in [{x[:, 0].min():.4f}, {x[:, 0].max():.4f}], "
            f"y in [{x[:, 1].min():.4f}, {x[:, 1].max():.4f}], z in [{x[:, 2].min():.3f}, {x[:, 2].max():.3f}]"
        )
        print(
            f"kernel {kernel}, gradient kernel {grad}, support radius {h:.4f} = {h / args.dx:.2f} dx; "
            f"boundary {enum_name(sim, bnd, 'ENUM_').lower()}; "
            f"time step {'fixed' if cfl == 0 else 'CFL method %d factor %.3g max %.3g' % (cfl, sim.getValueFloat(sim.CFL_FACTOR), sim.getValueFloat(sim.CFL_MAX_TIMESTEPSIZE))}; "
            f"viscosity method {vm} ({vname}){vpar}; "
            f"DFSPH maxError {ts.getValueFloat(sph.TimeStepDFSPH.MAX_ERROR)} %, "
            f"maxErrorV {ts.getValueFloat(sph.TimeStepDFSPH.MAX_ERROR_V)} %"
        )
        print(
            f"{'t':>6} {'max|v|/sqrt(gH)':>16} {'mean|v|/sqrt(gH)':>17} {'mean drho/rho0':>15} "
            f"{'mean compr.':>12} {'mean dt':>9} {'iters':>6} {'itersV':>6} "
            f"{'centroid drop/dx':>16} {'surface drop/dx':>15}"
        )

    def after_step():
        sim = sph.Simulation.getCurrent()
        fm = sim.getFluidModel(0)
        t = sph.TimeManager.getCurrent().getTime()
        ts = sim.getTimeStep()
        if "x0" not in st:
            header(sim, fm)
        st["steps"] += 1
        st["dt"] += sph.TimeManager.getCurrent().getTimeStepSize()
        st["it"] += ts.getValueInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS)
        st["itv"] += ts.getValueInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS_V)
        if t + 1e-9 < st["next"]:
            return
        x, v, rho = fluid_state(fm)
        speed = np.linalg.norm(v, axis=1)
        d = rho / 1000.0 - 1.0
        drop = (st["x0"][:, 1] - x[:, 1]) / args.dx
        k = st["steps"]
        print(
            f"{t:6.3f} {speed.max() / u:16.3e} {speed.mean() / u:17.3e} {d.mean():15.3e} "
            f"{np.maximum(d, 0).mean():12.3e} {st['dt'] / k:9.2e} {st['it'] / k:6.1f} {st['itv'] / k:6.1f} "
            f"{drop.mean():16.4f} {(st['top0'] - np.sort(x[:, 1])[-st['ntop']:].mean()) / args.dx:15.4f}",
            flush=True,
        )
        st.update(steps=0, dt=0.0, it=0, itv=0)
        st["next"] += args.every

    def first_step():
        # The fluid block is sampled at spacing 2 r: after the first step,
        # move the initial lattice to spacing `--lattice-scale` * 2 r (about
        # the middle of the tank's bottom) and start over from it.
        fm = sph.Simulation.getCurrent().getFluidModel(0)
        for i in range(fm.numActiveParticles()):
            x0 = np.array(fm.getPosition0(i))
            fm.setPosition0(i, [0.5 * W + args.lattice_scale * (x0[0] - 0.5 * W), args.lattice_scale * x0[1], x0[2]])
        base.reset()
        print(f"initial lattice spacing {args.lattice_scale:.6g} dx; restarted at t = "
              f"{sph.TimeManager.getCurrent().getTime():.3g}")
        base.setTimeStepCB(after_step)

    base.setTimeStepCB(first_step if args.lattice_scale != 1.0 else after_step)
    base.initSimulation()
    base.runSimulation()
    base.cleanup()


if __name__ == "__main__":
    main()
