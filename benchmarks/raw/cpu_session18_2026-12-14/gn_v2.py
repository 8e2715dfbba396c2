"""Prototype: _gauss_newton with the Jacobian built in the interleaved layout directly (no stack)."""
import numpy as np, jax.numpy as jnp
from endojax.control import nmpc as N

_CACHE = {}
def _inter(k, h):
    key = (h, id(k))
    if key not in _CACHE:
        e = np.zeros((h, 2 * h)); e[np.arange(h), 2 * np.arange(h)] = 1.0
        lint = np.zeros((h, 2 * h)); lint[:, 1::2] = k.later
        hint = np.zeros((h, 2 * h)); hint[:, 1::2] = k.head1
        m_all = np.concatenate([k.pos1, k.vel1], axis=0)
        _CACHE[key] = (e, lint, hint, m_all)
    return _CACHE[key]

def gauss_newton_v2(config, mats, d, u, mu, rho, rollout=None):
    print("v2 traced")
    del mats
    h, dt = config.horizon, config.dt_s
    dtype = u.dtype
    k = N._consts(h, config.dt_s, config.smoothing)
    e_np, lint_np, hint_np, m_np = _inter(k, h)
    v, w = u[:, 0], u[:, 1]
    comps = [a[0] for a in N._rollout_many(k, d.x0, v[None], w[None], d.gain)] if rollout is None else list(rollout)
    cos, sin = jnp.cos(comps[4][:-1]), jnp.sin(comps[4][:-1])
    c, s = v * cos, v * sin
    gdt = dt * d.gain
    t = jnp.stack([cos, sin])  # (2, H)
    tp = jnp.stack([-s, c])
    cmat = t[:, :, None] * jnp.asarray(e_np, dtype) + (gdt * tp)[:, :, None] * jnp.asarray(lint_np, dtype)  # (2, H, 2H)
    js = jnp.einsum("ri,bic->brc", jnp.asarray(m_np, dtype), cmat)  # (2 [x, y], 2H [pos, vel rows], 2H)
    d2, dx, dy = N._segment_table(comps[0][2:], comps[1][2:], d.seg)
    first = jnp.arange(d2.shape[-1]) == jnp.argmin(d2, axis=-1)[:, None]
    d2m = jnp.min(d2, axis=-1)
    dm = d.dm
    scale = 1.0 / (dm * jnp.sqrt(d2m + 0.25 * dm * dm))
    ngx = scale * jnp.sum(jnp.where(first, dx, 0.0), axis=-1)
    ngy = scale * jnp.sum(jnp.where(first, dy, 0.0), axis=-1)
    g = N._g_of_d2(d2m, dm)
    jg = ngx[:, None] * js[0, 1:h] + ngy[:, None] * js[1, 1:h]  # (H - 1, 2H)
    z = mu + rho * g
    active = z > 0
    near = active | (g >= N._G_NEAR)
    wn = jnp.where(near, jnp.where(active, rho, jnp.minimum(rho, config.near_rho)), 0.0)
    jac = jnp.concatenate([js.reshape(4 * h, 2 * h), d.gain * jnp.asarray(hint_np, dtype), jg], axis=0)
    order = (0, 2, 1, 3, 4)  # rows: x, vx, y, vy, theta
    err = jnp.stack([comps[i][1:] - d.x_ref[1:, i] for i in order], axis=0)
    sw2 = 2.0 * d.sw.T[np.array(order)]
    wvec = jnp.concatenate([sw2.reshape(-1), wn])
    evec = jnp.concatenate([(sw2 * err).reshape(-1), jnp.where(active, z, 0.0)])
    both = jac.T @ jnp.concatenate([wvec[:, None] * jac, evec[:, None]], axis=1)
    rdiag = jnp.broadcast_to(2.0 * d.rw, (h, 2)).reshape(-1)
    grad = both[:, -1] + rdiag * (u - d.u_rl).reshape(-1)
    diag = jnp.sum(wvec[:, None] * jac * jac, axis=0) + rdiag
    eye = jnp.eye(2 * h, dtype=dtype)
    hess = both[:, :-1] + eye * (rdiag + config.damping * diag + 1e-9 * jnp.max(diag) + 1e-12)
    metric = jnp.sum(jnp.abs(hess), axis=1).reshape(h, 2)
    return grad, hess, metric
