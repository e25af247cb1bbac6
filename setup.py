"""The build of the world's compiled tick (world/sensors.pyx, world/drive.pyx, with Cython);
everything else about the package is in pyproject.toml."""

from Cython.Build import cythonize
from setuptools import Extension, setup

# No fused multiply-add: each operation rounds as numpy's does, so runs are the same bit for bit.
FLAGS = ["-ffp-contract=off"]

setup(
    ext_modules=cythonize(
        [
            Extension(f"world.{name}", [f"world/{name}.pyx"], extra_compile_args=FLAGS)
            for name in ("sensors", "drive")
        ]
    )
)
