"""Session 35: the fixed Newton iterations, XLA against the Pallas kernel, on random problems of the 10-segment
wire's size (nv 29, nefc 57, one equality row): agreement and time per batched call (the whole solve: M's factorisation, the warm start, the iterations)."""
import json, os, sys, time
import jax, jax.numpy as jnp, numpy as np
from endojax.sim import newton, newton_pallas

# NV / NEFC / ITERS vary the problem (e.g. ITERS=0: factorisation, warm start and forces only; NEFC=24: a 32-row table)
nv, nefc, ne, iters = int(os.environ.get("NV", 29)), int(os.environ.get("NEFC", 57)), 1, int(os.environ.get("ITERS", 6))
out = []
for B in [int(b) for b in os.environ.get("BATCHES", "8192,32768").split(",")]:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(B, nv, nv)).astype(np.float32)
    M = A @ A.transpose(0, 2, 1) / nv + np.eye(nv, dtype=np.float32)
    J = rng.normal(size=(B, nefc, nv)).astype(np.float32)
    D = rng.uniform(0.5, 2.0, size=(B, nefc)).astype(np.float32)
    aref = rng.normal(size=(B, nefc)).astype(np.float32)
    fs = rng.normal(size=(B, nv)).astype(np.float32)
    a0 = rng.normal(size=(B, nv)).astype(np.float32)
    x = [jnp.asarray(v) for v in (M, J, D, aref, fs, a0)]
    variants = {"xla": lambda m, j, d, r, f, a: newton.solve_arrays(m, j, d, r, ne, f, a, iters)[1]}
    # FORMS: linear:chunk[:reload], e.g. "gauss_jordan:16,gauss_jordan:16:reload"
    forms = [v.split(":") for v in
             os.environ.get("FORMS", "gauss_jordan:16,gauss_jordan:0,cholesky:16,cholesky:0").split(",")]
    for w in [int(v) for v in os.environ.get("WARPS", "1,4").split(",")]:
        for form in forms:
            lin, chunk, reload = form[0], int(form[1]), len(form) > 2 and form[2] == "reload"
            variants[f"pallas_w{w}_{lin}_chunk{chunk}" + ("_reload" if reload else "")] = (
                lambda w, lin, chunk, reload: lambda m, j, d, r, f, a: newton_pallas.solve(
                    m, j, d, r, ne, f, a, iters, num_warps=w, linear=lin, line_chunk=chunk, reload=reload)[1]
            )(w, lin, chunk, reload)
    ref = None
    for name, fn in variants.items():
        try:
            with jax.default_matmul_precision("highest"):
                f = jax.jit(jax.vmap(fn))
                t = time.time(); r = jax.block_until_ready(f(*x)); compile_s = time.time() - t
            ts = []
            for _ in range(10):
                t = time.perf_counter(); jax.block_until_ready(f(*x)); ts.append(time.perf_counter() - t)
            r = np.asarray(r)
            if ref is None:
                ref = r
            rec = {"batch": B, "variant": name, "iterations": iters, "nv": nv, "nefc": nefc, "compile_s": round(compile_s, 2),
                   "ms_median": round(1e3 * float(np.median(ts)), 4), "ms_min": round(1e3 * min(ts), 4),
                   "max_abs_diff_vs_xla": float(np.abs(r - ref).max()), "max_abs": float(np.abs(ref).max()),
                   "finite": bool(np.isfinite(r).all()), "device": jax.devices()[0].device_kind}
        except Exception as e:  # noqa: BLE001 (a variant that does not lower is a result too)
            rec = {"batch": B, "variant": name, "error": repr(e)[:600]}
        print(json.dumps(rec), flush=True)
        out.append(rec)
json.dump(out, open(os.path.join(os.environ.get("OUT", "."), "newton_kernel35.json"), "w"), indent=1)
