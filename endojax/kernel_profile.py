"""Where a compiled program's time goes: its kernels from a JAX profiler trace, attributed to named scopes.

`profile_compiled` runs a compiled program a few times under `jax.profiler.trace`, reads the Perfetto trace
JAX writes, keeps the kernel events of that program (device events on a GPU; on the CPU the thunks XLA
executes, without the while loops and calls that contain them) and joins each to its HLO instruction, whose
`op_name` metadata carries the `jax.named_scope`s it was traced under (e.g. `physics/solve`). Summed per
scope and per instruction, per call, this is the measured breakdown of one fused program: unlike timing
stages compiled one by one, it sees the fusions XLA made across them. `busy_fraction` (kernel time over wall
time) says whether the device computes or waits for launches: a latency-bound program has a low one.

Times are microseconds per call of the program. Tracing slows kernels (on the 2-core CPU the fast NMPC step's
kernels summed to 2.2 ms traced against 1.4 ms of untraced wall; XLA:CPU also overlaps kernels on its threads),
so read the shares, and wall times from the untraced calls (`wall_us`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import gzip
import json
import re
import tempfile
import time
from collections import defaultdict
from typing import Any, Callable, Sequence

import jax

# Instructions whose trace events contain other kernels' events (counting them would count twice).
_CONTAINERS = {"while", "conditional", "call", "async-start", "async-done", "async-update", "tuple",
               "get-tuple-element", "parameter", "constant", "bitcast"}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = (.*)$")
_OPCODE = re.compile(r"[\]}) ]\s*([a-z][\w\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


@dataclasses.dataclass(frozen=True)
class KernelProfile:
    """A program's measured kernels. Times in microseconds per call."""

    module: str  # the HLO module's name (e.g. jit_run)
    calls: int  # traced calls
    wall_us: float  # median wall time of one untraced call
    kernel_us: float  # summed kernel time of one traced call
    by_scope: dict  # scope -> kernel us per call, largest first
    launches_by_scope: dict  # scope -> kernel launches per call
    top_ops: list  # [{"op", "opcode", "scope", "us", "count", "source"}] per call, largest first; source: the
    # last three components of the instruction's op_name (what JAX traced it from)

    @property
    def kernels_per_call(self) -> float:
        return sum(self.launches_by_scope.values())

    @property
    def busy_fraction(self) -> float:
        """Kernel time over wall time (may exceed 1 where kernels overlap, as XLA:CPU's do)."""
        return self.kernel_us / self.wall_us if self.wall_us > 0 else float("nan")

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "kernels_per_call": self.kernels_per_call,
                "busy_fraction": self.busy_fraction}


def hlo_instructions(hlo_text: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (opcode, op_name metadata) for every instruction of an optimized HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        name, rest = m.groups()
        op = _OPCODE.search(" " + rest.split(", metadata=")[0])
        meta = _OP_NAME.search(rest)
        out[name] = (op.group(1) if op else "?", meta.group(1) if meta else "")
    return out


def module_name(hlo_text: str) -> str:
    m = re.search(r"^HloModule ([\w.\-]+)", hlo_text, flags=re.M)
    if not m:
        raise ValueError("no 'HloModule' line in the HLO text")
    return m.group(1)


def scope_of(op_name: str, scopes: Sequence[str]) -> str:
    """The first of `scopes` that appears as a path component run of `op_name`, else "other"."""
    parts = op_name.split("/")
    for s in scopes:
        want = s.split("/")
        n = len(want)
        if any(parts[i:i + n] == want for i in range(len(parts) - n + 1)):
            return s
    return "other"


def read_trace(trace_dir: str) -> list[dict]:
    files = sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))
    if not files:
        raise RuntimeError(f"jax.profiler wrote no Perfetto trace under {trace_dir}")
    with gzip.open(files[-1]) as f:
        data = json.load(f)
    return data["traceEvents"] if isinstance(data, dict) else data


def summarise(events: list[dict], hlo_text: str, calls: int, scopes: Sequence[str], wall_us: float,
              top: int = 25) -> KernelProfile:
    """Attribute the kernel events of `hlo_text`'s module in `events` (Perfetto JSON) to instructions and scopes."""
    module = module_name(hlo_text)
    instrs = hlo_instructions(hlo_text)
    proc = {e["pid"]: e["args"].get("name", "") for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {p for p, n in proc.items() if n.startswith("/device:")}
    us, count = defaultdict(float), defaultdict(int)
    for e in events:
        if e.get("ph") != "X":
            continue
        args = e.get("args") or {}
        if device_pids and e.get("pid") not in device_pids:
            continue  # on a GPU: device time only, not the host's launch events
        if args.get("hlo_module", module) != module:
            continue
        op = args.get("hlo_op") or e.get("name", "")
        opcode = instrs.get(op, ("?", ""))[0]
        if opcode in _CONTAINERS or (op not in instrs and not device_pids):
            continue  # host events that are not a kernel of this program
        us[op] += float(e.get("dur", 0.0))
        count[op] += 1
    if not us:
        raise RuntimeError(f"the trace holds no kernel events of module {module}")
    by_scope, launches = defaultdict(float), defaultdict(float)
    rows = []
    for op, t in us.items():
        opcode, op_name = instrs.get(op, ("?", ""))
        sc = scope_of(op_name, scopes)
        by_scope[sc] += t / calls
        launches[sc] += count[op] / calls
        rows.append({"op": op, "opcode": opcode, "scope": sc, "us": t / calls, "count": count[op] / calls,
                     "source": "/".join(op_name.split("/")[-3:])})
    rows.sort(key=lambda r: -r["us"])
    order = sorted(by_scope, key=lambda s: -by_scope[s])
    return KernelProfile(
        module=module, calls=calls, wall_us=wall_us, kernel_us=sum(us.values()) / calls,
        by_scope={s: by_scope[s] for s in order}, launches_by_scope={s: launches[s] for s in order},
        top_ops=rows[:top])


def profile_compiled(compiled: Any, args: Callable[[int], tuple] | tuple, scopes: Sequence[str], calls: int = 3,
                     trace_dir: str | None = None, top: int = 25) -> KernelProfile:
    """Trace `calls` calls of `compiled` (a `jax.stages.Compiled`) and summarise its kernels.

    args: the call's arguments, or a function of the call index returning them (e.g. fresh PRNG keys).
    scopes: named-scope paths to sum over (`jax.named_scope` names, nested ones as "a/b"); the rest is "other".
    The program is called once untraced first (warm-up) and `calls` times untraced for the wall time.
    """
    get = args if callable(args) else (lambda i: args)
    jax.block_until_ready(compiled(*get(0)))
    walls = []
    for i in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*get(i)))
        walls.append(time.perf_counter() - t0)
    wall_us = 1e6 * sorted(walls)[len(walls) // 2]
    with tempfile.TemporaryDirectory() if trace_dir is None else contextlib.nullcontext(trace_dir) as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for i in range(calls):
                jax.block_until_ready(compiled(*get(i)))
        events = read_trace(d)
    return summarise(events, compiled.as_text(), calls, scopes, wall_us, top)


def markdown(profile: KernelProfile, title: str) -> str:
    """A report: per-scope shares and the top kernels."""
    p = profile
    lines = [f"# {title}", "",
             f"Module `{p.module}`, {p.calls} traced calls: {p.kernel_us:,.0f} us of kernels per call "
             f"({p.kernels_per_call:,.0f} kernels), {p.wall_us:,.0f} us wall per untraced call "
             f"(busy fraction {p.busy_fraction:.2f}).", "",
             "| scope | us per call | share | launches per call |", "|---|---|---|---|"]
    for s, t in p.by_scope.items():
        lines.append(f"| {s} | {t:,.0f} | {t / p.kernel_us:.1%} | {p.launches_by_scope[s]:,.0f} |")
    lines += ["", "| kernel | opcode | scope | source | us per call | launches per call |", "|---|---|---|---|---|---|"]
    for r in p.top_ops:
        lines.append(f"| `{r['op']}` | {r['opcode']} | {r['scope']} | `{r['source']}` | {r['us']:,.1f} | {r['count']:g} |")
    return "\n".join(lines) + "\n"
