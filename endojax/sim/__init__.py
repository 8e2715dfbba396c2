"""endojax.sim: the guidewire's MuJoCo model, its MJX physics and the SDF wall contact.

MJX (mujoco-mjx 3.17 to 4.2 at least) prints "Failed to import warp" and "Failed to import
mujoco_warp" on import when the optional NVIDIA Warp backend is not installed. endojax runs MJX's
JAX backend only, so without Warp those two lines are noise in every command's output: the package
imports MJX once here, before its modules do, with that print captured. With Warp installed nothing
is captured (a failing Warp install is worth seeing).
"""

import contextlib
import importlib.util
import io


def _import_mjx_quietly() -> None:
    if importlib.util.find_spec("warp") is not None:
        return
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx  # noqa: F401


_import_mjx_quietly()
