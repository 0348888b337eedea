"""Build of the optional compiled RANSAC loop; everything else is in pyproject.toml.

``optional=True``: where the C++ compiler or <dlfcn.h> is missing the install goes on without it,
and ``gluestick_loc.localization.hybrid_ransac`` then runs its pure-Python loop, saying so once.
"""

import sys

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "gluestick_loc.localization._ransac_core",
            ["gluestick_loc/localization/_ransac_core.cpp"],
            extra_compile_args=["-O3", "-std=c++17"] if sys.platform != "win32" else [],
            libraries=["dl"] if sys.platform.startswith("linux") else [],
            optional=True,
        )
    ]
)
