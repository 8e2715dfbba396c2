"""endojax.env"""

import endojax.sim  # noqa: F401  (first: it imports MJX without Warp's import-time print; brax imports MJX)
