"""Session 35: benchmarks/env_nvidia-h200_newton_pallas_session35.{json,md} from the raw call files (run from the
repository root)."""
import glob, json
raw = "benchmarks/raw/gpu_h200_session35_2026-12-25"
rows = []
for f in sorted(glob.glob(f"{raw}/call*/rows/rows.jsonl")) + sorted(glob.glob(f"{raw}/call*/rows/row*.log")):
    call = f.split("/")[3]
    for line in open(f):
        if line.startswith("{"):
            r = json.loads(line); r["call"] = call; rows.append(r)
micro = []
for f in sorted(glob.glob(f"{raw}/call*/newton_kernel35.json")):
    for r in json.load(open(f)):
        r["call"] = f.split("/")[3]; micro.append(r)
json.dump({"env_rows": rows, "solve_microbenchmark": micro}, open("benchmarks/env_nvidia-h200_newton_pallas_session35.json", "w"), indent=1)
def solver(r):
    o = r.get("overrides", {})
    if o.get("solver") == "NewtonFixed":
        return f"NewtonFixed {o.get('solver_iterations')}, {o.get('newton_kernel', 'xla')}"
    return f"MJX Newton {r['solver_iterations']} / {r['ls_iterations']}"
L = ["# The fixed Newton solve as one Pallas kernel: NVIDIA H200 (session 35, 2026-12-25)", "",
     "`experiments/bench_env.py --batches B --segments 10 --sdf grid --steps 20 --repeats 2 --set ...` "
     "(`benchmarks/raw/session5_gpu_scripts/newton_kernel35*.sh`); jax 0.11.2, mujoco 4.0.1, mujoco-mjx 3.17.0, "
     "`XLA_FLAGS=--xla_gpu_autotune_level=0`; 10-segment wire, 0.5 mm grid SDF, 5 ms timestep (27 substeps), random "
     "forward-biased actions with auto-reset; a failure is a non-finite state or a capsule more than 1 mm past the wall. "
     "Rows of one call come from one machine; raw files and notes: `benchmarks/raw/gpu_h200_session35_2026-12-25/`.", "",
     "| call | device | batch | solver | env steps/s | physics steps/s | failures | per 10^6 | non-finite | compile s | peak MiB |",
     "|---|---|---|---|---|---|---|---|---|---|---|"]
for r in rows:
    L.append(f"| {r['call']} | {r['device']} | {r['batch']} | {solver(r)} | {r['env_steps_per_s']:,.0f} | "
             f"{r['physics_steps_per_s']:,.0f} | {r['failures']:.0f} | {1e6 * r['failures'] / r['env_steps']:.0f} | "
             f"{r['failures_nonfinite']:.0f} | {r['compile_s']:.1f} | {r['peak_memory_bytes'] / 2**20:,.0f} |")
L += ["", "The solve alone (`newton_kernel35.py`: random problems of this wire's size, nv 29, nefc 57, 6 Newton steps, "
      "the whole solve, `jit(vmap)`, median of 10 calls; the XLA row is `newton.solve_arrays` in the same process):", "",
      "| call | device | batch | variant | ms per call | max abs diff vs XLA |", "|---|---|---|---|---|---|"]
for r in micro:
    if "error" in r:
        L.append(f"| {r['call']} | | {r['batch']} | {r['variant']} | error: {r['error'][:80]} | |"); continue
    L.append(f"| {r['call']} | {r['device']} | {r['batch']} | {r['variant']} | {r['ms_median']:.2f} | {r['max_abs_diff_vs_xla']:.1e} |")
L += ["", "Call 1's variants `pallas_wN` are the kernel of commit 73ad687 (Cholesky and two substitutions per linear solve, "
      "the whole 64 x 64 line-search table; `linear=\"cholesky\", line_chunk=0` today) with N warps per program. "
      "Call 2 (another H200) ran the default form (Gauss-Jordan, the table in blocks of 16) beside call 1's; its two env "
      "rows (MJX 8 / 8 and NewtonFixed 8 + Pallas at 8192) ran past their 95 s limits before printing. So no call has "
      "a same-machine MJX row: MJX 8 / 8 at 32768 gave 41.7k (session 34) and 42.1k (session 32) on other H200s."]
open("benchmarks/env_nvidia-h200_newton_pallas_session35.md", "w").write("\n".join(L) + "\n")
print("\n".join(L))
