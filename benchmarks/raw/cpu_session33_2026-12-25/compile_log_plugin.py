import json, os, time
import pytest
_cur = {"id": "collect"}
_out = open(os.environ.get("COMPILE_LOG", "/tmp/compile_log.jsonl"), "a")
def _listener(event, duration, **kw):
    if duration >= 0.3:
        _out.write(json.dumps({"test": _cur["id"], "event": event.split("/")[-1], "fun": kw.get("fun_name"), "s": round(duration, 2)}) + "\n"); _out.flush()
import jax
jax.monitoring.register_event_duration_secs_listener(_listener)
@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _cur["id"] = item.nodeid
    t = time.time()
    yield
    _out.write(json.dumps({"test": item.nodeid, "event": "TEST_TOTAL", "s": round(time.time() - t, 2)}) + "\n"); _out.flush()
