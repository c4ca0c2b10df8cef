"""The compiled parts of the package: the CAN medium's hot path (hil/core/_cmedium.c, docs/compiled-core.md),
the DBC codecs' plain layouts (hil/core/_ccodec.c), and the master's per-slot work: the arm's task Jacobian (hil/arm/_cchain.c) and the control law
(master/_claw.c), docs/simulation.md.

Everything else is in pyproject.toml; `pip install -e .` (./setup-venv.sh) builds the extension
with the machine's C compiler and Python headers.
"""

from setuptools import Extension, setup

# no fused multiply-add: every number is computed with the reference's double operations, in its order
FLAGS = ["-O2", "-std=gnu11", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
         "-Wno-missing-field-initializers", "-Wno-cast-function-type"]

setup(ext_modules=[
    Extension("hil.core._cmedium", ["hil/core/_cmedium.c"], extra_compile_args=FLAGS),
    Extension("hil.core._ccodec", ["hil/core/_ccodec.c"], extra_compile_args=FLAGS),
    Extension("hil.arm._cchain", ["hil/arm/_cchain.c"], extra_compile_args=FLAGS),
    Extension("master._claw", ["master/_claw.c"], extra_compile_args=FLAGS),
])
