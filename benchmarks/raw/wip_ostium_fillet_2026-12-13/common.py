import numpy as np, jax, jax.numpy as jnp
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env

def build(kw, tgt, tree=None):
    kw = {"n_body": 6, "n_tip": 4, **kw}
    env = make_env(tree or default_arch(), targets=(tgt,), max_steps=1000, **kw)
    mj = env.physics.mj_model; nb = env.wire.n_body
    is_tip_j = np.zeros(mj.njnt, bool); is_tip_d = np.zeros(mj.nv, bool); is_bend_j = np.arange(mj.njnt) >= 2
    is_bend_d = np.zeros(mj.nv, bool)
    for j in range(2, mj.njnt):
        i = j - 1
        adr = mj.jnt_dofadr[j]; nd = 3 if mj.jnt_type[j] == 1 else 1
        is_bend_d[adr:adr + nd] = True
        if i >= nb:
            is_tip_j[j] = True; is_tip_d[adr:adr + nd] = True
    orig_model = env._model
    def _model(info):
        m, tree = orig_model(info)
        ts, bs = info.get("tip_s", 1.0), info.get("body_s", 1.0)
        sj = jnp.where(is_tip_j, ts, jnp.where(is_bend_j, bs, 1.0))
        sd = jnp.where(is_tip_d, ts, jnp.where(is_bend_d, bs, 1.0))
        m = m.replace(jnt_stiffness=m.jnt_stiffness * sj, dof_armature=m.dof_armature * sd,
                      dof_damping=m.dof_damping * sd)
        if "mu" in info:
            from endojax.sim import physics as P
            m = P.set_friction(m, info["mu"])
        return m, tree
    env._model = _model
    return env

def smooth_union_sdf(tree, k):
    """per-branch exact union, then quadratic smooth-min across branches (fillet k mm)."""
    from endojax.anatomy.vessel import _round_cone_sdf
    nb = len(tree.branch_names)
    onehot = (tree.seg_branch[None, :] == jnp.arange(nb)[:, None])  # (B, S)
    def one(q):
        d = _round_cone_sdf(q, tree.seg_a_mm, tree.seg_b_mm, tree.seg_ra_mm, tree.seg_rb_mm)[0]
        db = jnp.min(jnp.where(onehot, d[None, :], 1e6), axis=1)  # (B,)
        out = db[0]
        for i in range(1, nb):
            b = db[i]
            h = jnp.maximum(k - jnp.abs(out - b), 0.0) / k
            out = jnp.minimum(out, b) - h * h * k * 0.25
        return out
    def f(p):
        flat = p.reshape(-1, 3)
        return jax.vmap(one)(flat).reshape(p.shape[:-1])
    return f

def patch_smooth(env, k):
    from endojax.sim import contact as contact_lib
    radius = env.introducer_radius_mm
    def sdf_fn(tree):
        s = smooth_union_sdf(tree, k)
        def fn(p):
            intro = contact_lib.introducer_sdf(p, tree.insertion_point_mm, tree.insertion_dir, env.wire.length_mm + 10.0, radius)
            return jnp.minimum(s(p), intro)
        return fn
    env.sdf_fn = sdf_fn
    return env
