import runpy, sys
from endojax.control import nmpc
if sys.argv[1] == "unroll":
    nmpc._UNROLL_SEGMENTS_MAX = 10**6
runpy.run_path(sys.argv[0].replace("dist_probe.py", "min_distance_forms_probe.py"), run_name="__main__")
