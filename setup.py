"""Build of the optional compiled simulation frame; everything else is in pyproject.toml.

The extension is optional: where it cannot be compiled, shieldpis runs the same models in numpy."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "shieldpis.models._kernel",
            ["shieldpis/models/_kernel.c"],
            # IEEE arithmetic as written: no contraction into fused multiply-adds, no fast-math reassociation
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-fno-math-errno", "-std=c99"],
            optional=True,
        )
    ]
)
