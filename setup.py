"""Only here because cffi_modules and build_clib libraries are setup() keywords;
the metadata is in pyproject.toml."""
import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parent / "c_kernels"))
sys.path.insert(0, str(Path(__file__).resolve().parent / "plant"))
from build_joint_law import C_LIBRARIES as JOINT_LAW_LIBRARIES  # noqa: E402
from build_rk4 import C_LIBRARIES as PLANT_LIBRARIES  # noqa: E402

setup(
    cffi_modules=["c_kernels/build_joint_law.py:ffibuilder",
                  "plant/build_rk4.py:ffibuilder"],
    libraries=JOINT_LAW_LIBRARIES + PLANT_LIBRARIES,
)
