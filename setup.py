"""Builds the native Thelen 2003 muscle (envs/native/thelen.c) against the MuJoCo headers of the
mujoco wheel; the metadata is in pyproject.toml. The library is loaded with ctypes
(envs/thelen.py), not imported: it uses no Python API."""
import os

import mujoco
from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "envs._thelen", sources=["envs/native/thelen.c"],
    include_dirs=[os.path.join(os.path.dirname(mujoco.__file__), "include")],
    extra_compile_args=["-O2", "-std=c99", "-fvisibility=default"],
)])
