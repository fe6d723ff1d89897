"""Build of the C extensions ``exocli.sim._plantcore`` and ``exocli.runtime._observercore``
(everything else is in pyproject.toml).

``pip install -e .`` (``make setup``) compiles them; ``-ffp-contract=off`` keeps every
multiply-add a separate IEEE operation, as in the pure-Python reference of the plant step,
so results are bit-identical to it (tests/test_sim_physics.py checks that).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "exocli.sim._plantcore",
            sources=["exocli/sim/_plantcore.c"],
            depends=["exocli/_cshared.h"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
        ),
        # the observer's per-tick arithmetic (the runtime's; shares exocli/_cshared.h)
        Extension(
            "exocli.runtime._observercore",
            sources=["exocli/runtime/_observercore.c"],
            depends=["exocli/_cshared.h"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
        ),
    ],
)
