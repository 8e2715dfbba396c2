"""kernel_profile: HLO parsing, scope attribution by hand, and a traced toy program."""

import jax
import jax.numpy as jnp
import pytest

from endojax import kernel_profile as kp

HLO = """HloModule jit_toy, entry_computation_layout={(f32[4]{0})->f32[4]{0}}

%body (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %add_fusion = f32[4]{0} fusion(%p), kind=kLoop, calls=%f, metadata={op_name="jit(toy)/while/body/a/b/add"}
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %dot.3 = f32[4]{0} dot(%x, %x), lhs_contracting_dims={0}, metadata={op_name="jit(toy)/a/dot_general"}
  %while.1 = (s32[], f32[4]{0}) while(%tuple), condition=%c, body=%body
  ROOT %sort.2 = f32[4]{0} sort(%dot.3), dimensions={0}, metadata={op_name="jit(toy)/sort"}
}
"""


def test_hlo_instructions_and_scopes():
    ins = kp.hlo_instructions(HLO)
    assert ins["add_fusion"] == ("fusion", "jit(toy)/while/body/a/b/add")
    assert ins["dot.3"] == ("dot", "jit(toy)/a/dot_general")
    assert ins["while.1"][0] == "while"
    assert ins["sort.2"] == ("sort", "jit(toy)/sort")
    assert kp.module_name(HLO) == "jit_toy"
    # the first matching scope wins; "a/b" needs both components in a row, "b" alone does not match "ab"
    assert kp.scope_of("jit(toy)/while/body/a/b/add", ["a/b", "a"]) == "a/b"
    assert kp.scope_of("jit(toy)/a/dot_general", ["a/b", "a"]) == "a"
    assert kp.scope_of("jit(toy)/ab/x", ["b", "a"]) == "other"
    with pytest.raises(ValueError, match="HloModule"):
        kp.module_name("no module here")


def test_summarise_hand_computed():
    ev = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        # two calls: add_fusion 3 + 5 us, dot 10 + 10 us, sort 2 us once; the while's own event contains them
        {"ph": "X", "pid": 1, "dur": 3.0, "name": "add_fusion", "args": {"hlo_module": "jit_toy", "hlo_op": "add_fusion"}},
        {"ph": "X", "pid": 1, "dur": 5.0, "name": "add_fusion", "args": {"hlo_module": "jit_toy", "hlo_op": "add_fusion"}},
        {"ph": "X", "pid": 1, "dur": 10.0, "name": "dot.3", "args": {"hlo_module": "jit_toy", "hlo_op": "dot.3"}},
        {"ph": "X", "pid": 1, "dur": 10.0, "name": "dot.3", "args": {"hlo_module": "jit_toy", "hlo_op": "dot.3"}},
        {"ph": "X", "pid": 1, "dur": 2.0, "name": "sort.2", "args": {"hlo_module": "jit_toy", "hlo_op": "sort.2"}},
        {"ph": "X", "pid": 1, "dur": 99.0, "name": "while.1", "args": {"hlo_module": "jit_toy", "hlo_op": "while.1"}},
        {"ph": "X", "pid": 1, "dur": 50.0, "name": "dot.3", "args": {"hlo_module": "jit_other", "hlo_op": "dot.3"}},
        {"ph": "X", "pid": 1, "dur": 70.0, "name": "PjitFunction(toy)", "args": {}},
    ]
    p = kp.summarise(ev, HLO, calls=2, scopes=["a/b", "a"], wall_us=40.0)
    assert p.kernel_us == pytest.approx(15.0)
    assert p.kernels_per_call == pytest.approx(2.5)
    assert p.by_scope == pytest.approx({"a": 10.0, "a/b": 4.0, "other": 1.0})
    assert list(p.by_scope) == ["a", "a/b", "other"]
    assert p.launches_by_scope == {"a": 1.0, "a/b": 1.0, "other": 0.5}
    assert [r["op"] for r in p.top_ops] == ["dot.3", "add_fusion", "sort.2"]
    assert p.top_ops[1]["count"] == 1.0
    assert p.top_ops[1]["source"] == "a/b/add"
    assert p.busy_fraction == pytest.approx(15.0 / 40.0)
    # on a GPU only the device's events count (the host's launch events do not)
    gpu = [{"ph": "M", "pid": 7, "name": "process_name", "args": {"name": "/device:GPU:0"}},
           {"ph": "X", "pid": 7, "dur": 4.0, "name": "loop_add", "args": {"hlo_module": "jit_toy", "hlo_op": "add_fusion"}}]
    p = kp.summarise(ev + gpu, HLO, calls=1, scopes=["a/b"], wall_us=8.0)
    assert p.kernel_us == 4.0 and p.by_scope == {"a/b": 4.0}
    with pytest.raises(RuntimeError, match="no kernel events"):
        kp.summarise(ev[:1], HLO, calls=1, scopes=[], wall_us=1.0)


def test_profile_traced_program_attributes_the_heavy_scope():
    def f(x):
        with jax.named_scope("heavy"):
            y = x
            for _ in range(4):
                y = jnp.tanh(y @ x)
        with jax.named_scope("light"):
            z = jnp.sum(y[:2, :2]) + 1.0
        return z

    x = jnp.full((192, 192), 0.01, jnp.float32)
    compiled = jax.jit(f).lower(x).compile()
    p = kp.profile_compiled(compiled, (x,), ["heavy", "light"], calls=3)
    assert p.module == kp.module_name(compiled.as_text())
    assert p.wall_us > 0 and p.kernel_us > 0 and p.kernels_per_call >= 4
    assert p.by_scope["heavy"] > 5 * p.by_scope.get("light", 0.0)
    assert p.top_ops[0]["scope"] == "heavy"
    assert "heavy" in kp.markdown(p, "toy")
