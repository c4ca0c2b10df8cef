"""The compiled part of the package: the CAN medium's hot path (hil/core/_cmedium.c, docs/compiled-core.md).

Everything else is in pyproject.toml; `pip install -e .` (./setup-venv.sh) builds the extension
with the machine's C compiler and Python headers.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "hil.core._cmedium", ["hil/core/_cmedium.c"],
    # no fused multiply-add: every time is computed with the reference's double operations, in its order
    extra_compile_args=["-O2", "-std=gnu11", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
                        "-Wno-missing-field-initializers", "-Wno-cast-function-type"],
)])
