"""The compiled parts of the package (C with the CPython API), each with its Python reference:
- hil/core/_cmedium.c: the CAN medium's hot path (docs/compiled-core.md);
- hil/core/_ccodec.c: the DBC codecs' plain layouts; hil/core/_cplant.c: the joints' positions at a time;
- hil/arm/_cchain.c and master/_claw.c: the master's per-slot work, the task Jacobian and the control law;
  master/_clookahead.c: the lookahead schedulers' rollout (G, H, J);
- firmware_emu/_climit.c: the joints' limit timer; firmware_emu/_csensor.c: the F/T sensor's sample;
  hil/sim/_cengine.c: the simulator's event loop (docs/simulation.md).

Everything else is in pyproject.toml; `pip install -e .` (./setup-venv.sh) builds the extensions
with the machine's C compiler and Python headers.
"""

from setuptools import Extension, setup

# no fused multiply-add: every number is computed with the reference's double operations, in its order
FLAGS = ["-O2", "-std=gnu11", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
         "-Wno-missing-field-initializers", "-Wno-cast-function-type"]

setup(ext_modules=[
    Extension("hil.core._cmedium", ["hil/core/_cmedium.c", "hil/core/_cring_writer.c"],
              depends=["hil/_ccapi.h", "hil/_cmessage.h", "hil/_cring.h", "hil/core/_cring_writer.h"], extra_compile_args=FLAGS),
    Extension("hil.core._ccodec", ["hil/core/_ccodec.c"], depends=["hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("hil.core._cplant", ["hil/core/_cplant.c"], depends=["hil/_cargs.h", "hil/_ccapi.h", "hil/_cnode.h"], extra_compile_args=FLAGS),
    Extension("hil.arm._cchain", ["hil/arm/_cchain.c"], depends=["hil/_cargs.h", "hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("master._claw", ["master/_claw.c"], depends=["hil/_cargs.h", "hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("master._clookahead", ["master/_clookahead.c"], depends=["hil/_cargs.h"], extra_compile_args=FLAGS),
    Extension("master._cestimator", ["master/_cestimator.c"], depends=["hil/_cargs.h"], extra_compile_args=FLAGS),
    Extension("master._cmaster", ["master/_cmaster.c"], depends=["hil/_cnode.h", "hil/_cmessage.h", "hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("firmware_emu._climit", ["firmware_emu/_climit.c"], depends=["firmware_emu/_climit.h"], extra_compile_args=FLAGS),
    Extension("firmware_emu._cjoint", ["firmware_emu/_cjoint.c"], depends=["firmware_emu/_climit.h", "hil/_cnode.h", "hil/_cmessage.h", "hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("firmware_emu._csensor", ["firmware_emu/_csensor.c"], depends=["hil/_cnode.h", "hil/_cmessage.h", "hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("hil.results._chist", ["hil/results/_chist.c"], depends=["hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("hil.live._cring", ["hil/live/_cring.c"], depends=["hil/_cring.h"], extra_compile_args=FLAGS),
    Extension("hil.live._clogwriter", ["hil/live/_clogwriter.c"], depends=["hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("hil.live._cintake", ["hil/live/_cintake.c"], depends=["hil/_ccapi.h"], extra_compile_args=FLAGS),
    Extension("hil.sim._cengine", ["hil/sim/_cengine.c"], depends=["hil/_ccapi.h", "hil/_cmessage.h"], extra_compile_args=FLAGS),
])
