"""The ``backend="mjx"`` reference path of :class:`jaxstab.Robot`.

Runs ``mjx.kinematics``, ``mjx.com_pos``, ``mjx.jac`` and (for gravity) ``mjx.com_vel`` +
``mjx.rne`` at zero velocity on the full model, vmapped over the flattened batch. Off-path
joints stay at ``qpos0``. A moved base (``Robot.with_base``) is applied afterwards: poses and
Jacobian rows are rotated into the new world, and the model's gravity is replaced by the new
world's gravity vector expressed in the model frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _mjx():
    from mujoco import mjx  # imported lazily: it is slow to import and only the reference

    return mjx


def _model_and_data(robot):
    """The MJX model and zero data, built once per robot structure and per float width, with
    the model's gravity replaced by the robot's (its base's and gravity's leaves may be
    traced, so that part is not kept)."""
    x64 = bool(jax.config.jax_enable_x64)
    cache = robot._mjx_cache
    if x64 not in cache:
        mjx = _mjx()
        mj = robot._model
        m = mjx.put_model(mj, impl="jax")
        d = mjx.make_data(m)
        d = d.replace(qpos=jnp.asarray(mj.qpos0, dtype=d.qpos.dtype))
        cache[x64] = (m, d)
    m, d = cache[x64]
    g_model = jnp.asarray(robot._base_rot).T @ jnp.asarray(robot._gravity)
    m = m.replace(opt=m.opt.replace(gravity=jnp.asarray(g_model, dtype=m.opt.gravity.dtype)))
    return m, d


def kinematics(robot, q, want_gravity: bool = True):
    """``(pos, rot, jac, gravity)`` for ``q`` of shape ``(..., dof)``; gravity ``None`` if not wanted."""
    mjx = _mjx()
    m, d0 = _model_and_data(robot)
    dtype = q.dtype
    work = d0.qpos.dtype
    batch = q.shape[:-1]
    qadr = jnp.asarray(robot._qadr)
    dofadr = jnp.asarray(robot._dofadr)
    body = int(robot._tool_body)
    site = int(robot._tool_site)
    # Relative to site_xpos / site_xmat for a site tool, to xpos / xmat for a body tool.
    tpos = jnp.asarray(robot._offset_pos, dtype=work)
    trot = jnp.asarray(robot._offset_rot, dtype=work)
    bpos = jnp.asarray(robot._base_pos, dtype=work)
    brot = jnp.asarray(robot._base_rot, dtype=work)

    def mjx_call(f, *args):
        # MJX's own code follows JAX's default promotion rules (it broadcasts (3, 3) against
        # (3,)), whatever the process's strict settings
        with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
            return f(*args)

    def one(qi):
        d = d0.replace(qpos=d0.qpos.at[qadr].set(qi.astype(work)))
        d = mjx_call(mjx.kinematics, m, d)
        d = mjx_call(mjx.com_pos, m, d)
        if site >= 0:
            p, r = d.site_xpos[site], d.site_xmat[site]
        else:
            p, r = d.xpos[body], d.xmat[body]
        p = p + r @ tpos
        r = r @ trot
        jacp, jacr = mjx_call(mjx.jac, m, d, p, body)  # (nv, 3) each: transposed w.r.t. mj_jac
        jac = jnp.concatenate([brot @ jacp[dofadr].T, brot @ jacr[dofadr].T], axis=0)
        out_p = bpos + brot @ p
        out_r = brot @ r
        if want_gravity:
            d = mjx_call(mjx.com_vel, m, d)
            d = mjx_call(mjx.rne, m, d)
            g = d.qfrc_bias[dofadr]
        else:
            g = jnp.zeros((qi.shape[-1],), work)
        return out_p, out_r, jac, g

    flat = q.reshape((-1, q.shape[-1]))
    p, r, jac, g = jax.vmap(one)(flat)
    n = robot.dof
    p = p.reshape(batch + (3,)).astype(dtype)
    r = r.reshape(batch + (3, 3)).astype(dtype)
    jac = jac.reshape(batch + (6, n)).astype(dtype)
    g = g.reshape(batch + (n,)).astype(dtype) if want_gravity else None
    return p, r, jac, g
