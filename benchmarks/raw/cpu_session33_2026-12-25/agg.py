import json, sys, collections
rows=[json.loads(l) for l in open(sys.argv[1])]
tot=collections.defaultdict(lambda: collections.Counter())
tests={}
for r in rows:
    if r["event"]=="TEST_TOTAL": tests[r["test"]]=r["s"]; continue
    tot[r["test"]][r["event"]]+=r["s"]
for t in tests:
    c=tot[t]; print(f"{tests[t]:7.1f} total | trace {c['jaxpr_trace_duration']:6.1f} lower {c['jaxpr_to_mlir_module_duration']:5.1f} compile {c['backend_compile_duration']:6.1f} | {t.split('::')[-1][:70]}")
big=[r for r in rows if r["event"]!="TEST_TOTAL" and r["s"]>=2]
for r in big: print(f"  {r['s']:6.1f} {r['event'][:22]:22s} {str(r['fun'])[:40]:40s} {r['test'].split('::')[-1][:50]}")
