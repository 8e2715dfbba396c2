#!/bin/bash
# Session 32: GPU stress (>= 10^6 env steps in 125-step calls, episodes up to 125 steps) of the default 8/8 and of 6/6.
# (Since session 34 through stress34.sh, which takes the runs as RUNS; the commands are the same.)
RUNS="${RUNS:-solver_iterations=8;solver_iterations=6,ls_iterations=6}" exec bash "$(dirname "$0")/stress34.sh"
