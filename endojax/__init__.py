"""endojax: GPU-batched guidewire navigation for robotic endovascular intervention.

Units everywhere in the package: length in millimetres (mm), time in seconds (s),
mass in grams (g). Derived: force in micronewtons (uN = g*mm/s^2), stress/Young's
modulus in pascals (Pa = uN/mm^2), density in g/mm^3, angles in radians.

The public API is importable from here (loaded on first use, so `import endojax` stays cheap):

    from endojax import make_arch, VesselTree, GuidewireConfig, NavigationEnv, make_train, load_policy, refine

Importing endojax sets its XLA:CPU flag defaults in ``XLA_FLAGS`` and JAX's simplified handling of
closed-over constants (:mod:`endojax.compilation`; faster compiles; ``ENDOJAX_XLA_CPU_DEFAULTS=0`` leaves
XLA's and JAX's own). Import endojax before JAX for the second.
"""

from __future__ import annotations

import importlib

from endojax import compilation as _compilation

__version__ = "0.1.0"

_compilation.apply_cpu_defaults()  # before any JAX backend starts (XLA reads XLA_FLAGS once)
_compilation.apply_jax_defaults()  # before JAX is imported (it reads its JAX_* variables then)

_EXPORTS = {
    "VesselTree": "endojax.anatomy.vessel",
    "VesselError": "endojax.anatomy.vessel",
    "ArchConfig": "endojax.anatomy.arch",
    "make_arch": "endojax.anatomy.arch",
    "default_arch": "endojax.anatomy.arch",
    "make_bank": "endojax.anatomy.arch",
    "load_vessel": "endojax.anatomy.mesh",
    "load_asset": "endojax.anatomy.mesh",
    "CArm": "endojax.anatomy.projection",
    "GuidewireConfig": "endojax.sim.guidewire",
    "make_physics": "endojax.sim.physics",
    "NavigationConfig": "endojax.env.navigation",
    "NavigationEnv": "endojax.env.navigation",
    "make_env": "endojax.env.navigation",
    "TrainConfig": "endojax.agents",
    "TRAIN_PRESETS": "endojax.agents",
    "make_train": "endojax.agents",
    "train": "endojax.agents",
    "train_preset": "endojax.agents",
    "export_policy": "endojax.agents",
    "load_policy": "endojax.agents",
    "Policy": "endojax.agents",
    "NetworkConfig": "endojax.agents",
    "NMPCConfig": "endojax.control",
    "refine": "endojax.control",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'endojax' has no attribute {name!r}")
