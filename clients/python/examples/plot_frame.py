#!/usr/bin/env python3
"""Plot one frame of a partiflow run: particles coloured by a field, as a PNG.

Either open a result file::

    python plot_frame.py --mcap result.mcap --field c --out frame.png

or submit a scene to a server, wait for it and plot its result::

    python plot_frame.py --server 127.0.0.1:50051 --scene scene.toml --frame -1

(without ``--scene`` a small single-vortex scene is submitted). Needs the
``plot`` extra: ``pip install "partiflow-client[plot]"``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from partiflow_client import Client, Frame, read_frames

DEFAULT_SCENE = """\
name = "single vortex"
solver = "advect2d"
preset = "single_vortex"
[params]
period = 8.0
[resolution]
h = 0.02
[time]
end = 4.0
[output]
every = 1.0
fields = ["id", "c", "u", "v"]
precision = "f64"
"""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--mcap", type=Path, help="a result file to plot")
    source.add_argument("--server", metavar="HOST:PORT", help="submit --scene to this server's gRPC API")
    parser.add_argument("--scene", type=Path, help="scene TOML to submit (default: a small single vortex)")
    parser.add_argument("--frame", type=int, default=-1, help="frame index, negative from the end (default: -1)")
    parser.add_argument("--field", default="c", help="field to colour by (default: c; 'speed' = |(u, v)|)")
    parser.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG to write (default: frame.png)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the job (default: 600)")
    parser.add_argument("--show", action="store_true", help="also open a window (needs a display)")
    args = parser.parse_args(argv)
    if args.scene is not None and args.server is None:
        parser.error("--scene needs --server")
    return args


def fetch_result(server: str, scene_toml: str, directory: Path, timeout: float) -> Path:
    """Submit ``scene_toml`` to ``server``, wait for the job and download its MCAP."""
    with Client(server) as client:
        job = client.submit(scene_toml)
        print(f"submitted job {job.id}; waiting...", file=sys.stderr)
        job = client.wait(job.id, timeout=timeout)
        print(f"job {job.id} {job.state.name.lower()}: {job.frames} frames", file=sys.stderr)
        return client.download(job.id, directory / f"{job.id}.mcap")


def colour_values(frame: Frame, field: str):
    """The values to colour the particles by: a field, or ``speed`` from u and v."""
    import numpy as np

    if field == "speed" and field not in frame.fields and {"u", "v"} <= frame.fields.keys():
        return np.hypot(frame["u"], frame["v"])
    if field not in frame.fields:
        raise SystemExit(f"frame has no field {field!r}; it has {', '.join(frame.fields)}")
    return frame[field]


def plot(frame: Frame, field: str, out: Path, title: str, show: bool = False) -> None:
    """Scatter the frame's particles in the x-y plane coloured by ``field``; save a PNG at ``out``."""
    import matplotlib

    if not show or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        matplotlib.use("Agg")
        show = False
    import matplotlib.pyplot as plt

    values = colour_values(frame, field)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    size = max(0.5, min(20.0, 20000.0 / max(len(frame), 1)))
    points = ax.scatter(frame["x"], frame["y"], c=values, s=size, cmap="viridis", linewidths=0)
    fig.colorbar(points, ax=ax, label=field, shrink=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"{title}\nt = {frame.t:g}, {len(frame)} particles", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, format="png")
    if show:
        plt.show()
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the example; returns the exit status."""
    args = parse_args(argv)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print('matplotlib is missing: pip install "partiflow-client[plot]"', file=sys.stderr)
        return 2

    with tempfile.TemporaryDirectory() as tmp:
        if args.mcap is not None:
            path, title = args.mcap, args.mcap.name
        else:
            scene = args.scene.read_text() if args.scene is not None else DEFAULT_SCENE
            path = fetch_result(args.server, scene, Path(tmp), args.timeout)
            title = args.scene.stem if args.scene is not None else "single vortex"
        frames = read_frames(path)
        if not frames:
            print(f"{path} has no frames", file=sys.stderr)
            return 1
        try:
            frame = frames[args.frame]
        except IndexError:
            print(f"no frame {args.frame}: the run has {len(frames)} frames", file=sys.stderr)
            return 1
        plot(frame, args.field, args.out, title, show=args.show)
    print(f"wrote {args.out} (frame at t = {frame.t:g}, coloured by {args.field})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
