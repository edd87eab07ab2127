"""What the SPlisHSPlasH peer scripts of this folder share (not part of CI)."""

import json
import os
import tempfile

import pysplishsplash as sph


def models_dir():
    """The folder of the wheel's bundled models (boundary meshes)."""
    return os.path.join(os.path.dirname(os.sys.executable), "data", "models")


def simulator(scene, name):
    """Writes `scene` (a dict) as `name`.json into a fresh temporary folder
    and returns SPlisHSPlasH's simulator initialised on it, headless, with
    its output in that folder."""
    work = tempfile.mkdtemp(prefix="sph-peer-")
    path = os.path.join(work, name + ".json")
    with open(path, "w") as f:
        json.dump(scene, f, indent=1)
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=path, useGui=False, outputDir=os.path.join(work, "out"))
    return base
