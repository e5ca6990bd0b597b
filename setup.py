"""Builds the simulator's compiled kernel (hil/sim/_kernel.c) at install; everything else is in pyproject.toml.

The extension is optional: without a C compiler the install still succeeds and
the simulator steps the controller objects instead (``hil.sim.kernel`` says so
in one line).
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup

SOURCE = "hil/sim/_kernel.c"
digest = hashlib.sha256(Path(__file__).with_name("hil").joinpath("sim", "_kernel.c").read_bytes()).hexdigest()

setup(
    ext_modules=[
        Extension(
            "hil.sim._kernel",
            [SOURCE],
            define_macros=[("HIL_KERNEL_PYMODULE", "1"), ("HIL_KERNEL_SOURCE_HASH", f'"{digest}"')],
            # No contraction into FMAs and no reassociation: the kernel's arithmetic is the objects'.
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        )
    ]
)
