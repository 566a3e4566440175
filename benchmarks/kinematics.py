"""Benchmark: FK + Jacobian + gravity torque of the default dual Panda, both arms, float32, CPU.

Compared in the same interleaved rounds (``benchmarks/_timing.py``: every entry's first call
alone, compile for JAX programs; then ``--rounds`` rounds; median, min, max and IQR per entry;
ratios of medians per configuration with the spread of the per-round ratios):

* ``jaxstab``: ``Robot.kinematics``, the unrolled pure-JAX chain, on ``--n`` configurations;
* ``jaxstab_native``: the compiled chain (``jaxstab.kinematics.native.kinematics``, float64,
  the host's cores) that a screen's candidates use on a CPU, on ``--n`` configurations;
* ``mjx``: ``jit(vmap(...))`` of ``mjx.kinematics``, ``mjx.com_pos``, ``mjx.jac`` (both tools) and
  ``mjx.com_vel`` + ``mjx.rne`` (gravity = ``qfrc_bias`` at zero velocity) on ``--n-mjx``
  configurations (it is slow on a CPU), as XLA runs it;
* ``pytorch_kinematics``: batched FK + Jacobian of each arm's chain from example-robot-data's
  ``panda.urdf`` on ``--n`` configurations (no gravity term), torch's own threads;
* ``mujoco_c_loop``: MuJoCo's C functions (``mj_kinematics``, ``mj_comPos``, ``mj_comVel``,
  ``mj_jacSite``, ``mj_rne``) in a single-threaded Python loop on ``--n-c`` configurations,
  the outputs copied into arrays: over a pool of ``os.cpu_count()`` processes (each with its
  own ``MjData``, a contiguous part of the configurations) and on one core
  (``mujoco_c_loop_1core``). Its ``build`` phase is only the float64 copy of the joints.

A "configuration" is one joint vector per arm (14 joints): all numbers are for both arms. The
cost per configuration of MJX and the C loop does not depend on the count. MJX and the C loop
are checked against jaxstab (max relative difference).

    python benchmarks/kinematics.py --n 100000 [--rounds 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402


class MujocoLoop:
    """MuJoCo C in a Python loop over a part of the configurations (``ql``, ``qr``)."""

    def __init__(self, part):
        import mujoco

        import jaxstab

        self.mj = mujoco
        left, right = jaxstab.load_dual_arm()
        self.model = left.model
        self.d = mujoco.MjData(self.model)
        self.ia, self.ib = left.qpos_indices, right.qpos_indices
        self.va, self.vb = left.dof_indices, right.dof_indices
        self.sites = (self.model.site("left_tool").id, self.model.site("right_tool").id)
        self.part = part

    def build(self):
        self.qld = np.asarray(self.part["ql"], np.float64)
        self.qrd = np.asarray(self.part["qr"], np.float64)

    def solve(self):
        mj, model, d = self.mj, self.model, self.d
        n = len(self.qld)
        nv = model.nv
        pos = np.zeros((2, n, 3))
        rot = np.zeros((2, n, 3, 3))
        jac = np.zeros((2, n, 6, 7))
        grav = np.zeros((2, n, 7))
        jp = np.zeros((3, nv))
        jr = np.zeros((3, nv))
        bias = np.zeros(nv)
        for k in range(n):
            d.qpos[self.ia] = self.qld[k]
            d.qpos[self.ib] = self.qrd[k]
            mj.mj_kinematics(model, d)
            mj.mj_comPos(model, d)
            mj.mj_comVel(model, d)
            for a, (s, v) in enumerate(zip(self.sites, (self.va, self.vb))):
                mj.mj_jacSite(model, d, jp, jr, s)
                jac[a, k, :3] = jp[:, v]
                jac[a, k, 3:] = jr[:, v]
                pos[a, k] = d.site_xpos[s]
                rot[a, k] = d.site_xmat[s].reshape(3, 3)
            mj.mj_rne(model, d, 0, bias)
            grav[0, k] = bias[self.va]
            grav[1, k] = bias[self.vb]
        return dict(pos=pos, rot=rot, jac=jac, grav=grav)


def _concat_arms(outs):
    return {k: np.concatenate([o[k] for o in outs], axis=1) for k in outs[0]}


def _rel_err(ours, theirs, n):
    """Max over arms and outputs of max |a - b| / max(1, max |b|)."""
    err = 0.0
    for a in range(2):
        for mine, ref in zip(ours[a], theirs[a]):
            mine = np.asarray(mine, np.float64)[:n]
            ref = np.asarray(ref, np.float64)[:n].reshape(mine.shape)
            err = max(err, float(np.max(np.abs(mine - ref))) / max(1.0, float(np.max(np.abs(ref)))))
    return err


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="configurations for jaxstab and pk")
    ap.add_argument("--n-mjx", type=int, default=2_000, help="configurations for MJX")
    ap.add_argument("--n-c", type=int, default=5_000, help="configurations for the MuJoCo C loop")
    ap.add_argument(
        "--processes",
        type=int,
        default=None,
        help="processes of the C loop's pool (default os.cpu_count())",
    )
    ap.add_argument("--repeat", type=int, default=None, help="old name of --rounds")
    ap.add_argument("--skip", default="", help="comma list of peers to skip: mjx,pk,c")
    _timing.add_common_args(ap, _timing.results_path("kinematics_fk_jacobian_gravity.json"))
    args = ap.parse_args(argv)
    if args.repeat is not None:
        args.rounds = args.repeat
    skip = set(filter(None, args.skip.split(",")))
    bad = skip - {"mjx", "pk", "c"}
    if bad:
        ap.error(f"--skip: unknown {sorted(bad)}; choose from mjx, pk, c")

    import jax
    import jax.numpy as jnp

    import jaxstab

    left, right = jaxstab.load_dual_arm()
    model = left.model
    lo, hi = left.joint_limits
    rng = np.random.default_rng(0)
    ql = rng.uniform(lo, hi, size=(args.n, 7)).astype(np.float32)
    qr = rng.uniform(lo, hi, size=(args.n, 7)).astype(np.float32)

    bench = _timing.Bench(
        "kinematics: FK + Jacobian + gravity, dual Panda (both arms), float32",
        unit="configuration",
        rounds=args.rounds,
        extra_dists=("mujoco-mjx", "torch", "pytorch-kinematics"),
    )

    f = jax.jit(lambda a, b: (left.kinematics(a), right.kinematics(b)))
    jl, jr = jnp.asarray(ql), jnp.asarray(qr)
    bench.add(
        "jaxstab",
        lambda: f(jl, jr),
        n=args.n,
        kind="jaxstab",
        cores="XLA CPU (as is)",
        x64=False,
        gravity=True,
    )
    from jaxstab.kinematics import native as _native

    if _native.available():  # the compiled chain a CPU screen uses (float64, numpy in and out)
        bench.add(
            "jaxstab_native",
            lambda: (_native.kinematics(left, ql), _native.kinematics(right, qr)),
            n=args.n,
            kind="jaxstab",
            cores=f"{_native.thread_count()} threads",
            gravity=True,
            precision="float64 inside",
        )
    nm = min(args.n_mjx, args.n)
    nc = min(args.n_c, args.n)

    if "mjx" not in skip:
        from mujoco import mjx

        m = mjx.put_model(model, impl="jax")
        d0 = mjx.make_data(m)
        d0 = d0.replace(qpos=jnp.asarray(model.qpos0, dtype=d0.qpos.dtype))
        qa_l, qa_r = jnp.asarray(left.qpos_indices), jnp.asarray(right.qpos_indices)
        da_l, da_r = jnp.asarray(left.dof_indices), jnp.asarray(right.dof_indices)
        sites = [model.site("left_tool").id, model.site("right_tool").id]
        bodies = [int(model.site_bodyid[s]) for s in sites]

        def one(a, b):
            d = d0.replace(qpos=d0.qpos.at[qa_l].set(a).at[qa_r].set(b))
            d = mjx.kinematics(m, d)
            d = mjx.com_pos(m, d)
            out = []
            for s, bd, da in zip(sites, bodies, (da_l, da_r)):
                p = d.site_xpos[s]
                jp, jrr = mjx.jac(m, d, p, bd)
                out.append((p, d.site_xmat[s], jnp.concatenate([jp[da].T, jrr[da].T])))
            d = mjx.com_vel(m, d)
            d = mjx.rne(m, d)
            return out[0] + (d.qfrc_bias[da_l],), out[1] + (d.qfrc_bias[da_r],)

        g = jax.jit(jax.vmap(one))
        ml, mr = jl[:nm], jr[:nm]
        bench.add(
            "mjx",
            lambda: g(ml, mr),
            n=nm,
            kind="peer",
            cores="XLA CPU (as is)",
            x64=False,
            gravity=True,
        )

    if "pk" not in skip:
        import pytorch_kinematics as pk
        import torch

        dist = importlib.metadata.distribution("example-robot-data")
        urdf = next(
            str(dist.locate_file(p))
            for p in dist.files
            if str(p).endswith("panda_description/urdf/panda.urdf")
        )
        with open(urdf, "rb") as fh:
            chain = pk.build_serial_chain_from_urdf(fh.read(), "panda_hand_tcp").to(
                dtype=torch.float32
            )
        tl, tr = torch.from_numpy(ql), torch.from_numpy(qr)

        def run_pk():
            with torch.no_grad():
                return [
                    (chain.forward_kinematics(t).get_matrix(), chain.jacobian(t)) for t in (tl, tr)
                ]

        nt = torch.get_num_threads()
        bench.add(
            "pytorch_kinematics",
            run_pk,
            n=args.n,
            kind="peer",
            cores=f"torch {nt} thread{'s' if nt > 1 else ''}",
            gravity=False,
            torch_threads=nt,
        )

    if "c" not in skip:
        bench.add_loop_peer(
            "mujoco_c_loop",
            MujocoLoop,
            dict(ql=ql[:nc], qr=qr[:nc]),
            n=nc,
            processes=args.processes,
            combine=_concat_arms,
            gravity=True,
        )
    try:
        bench.run()
    finally:
        bench.close()

    ours = bench.output("jaxstab")
    if "mjx" not in skip:
        bench.entry("mjx").info["max_rel_err_vs_jaxstab"] = _rel_err(ours, bench.output("mjx"), nm)
    if "c" not in skip:
        for name in ("mujoco_c_loop", "mujoco_c_loop_1core"):
            o = bench.output(name)
            theirs = [tuple(o[k][a] for k in ("pos", "rot", "jac", "grav")) for a in range(2)]
            bench.entry(name).info["max_rel_err_vs_jaxstab"] = _rel_err(ours, theirs, nc)
    bench.report(reference="jaxstab")
    for e in bench.entries:
        if "max_rel_err_vs_jaxstab" in e.info:
            print(
                f"max relative difference jaxstab vs {e.name}: "
                f"{e.info['max_rel_err_vs_jaxstab']:.2e}"
            )
    bench.write(
        args.json,
        extra=dict(
            benchmark="kinematics: FK + Jacobian + gravity torque, default dual Panda (both arms), "
            "float32",
            config="one configuration = 7 joints per arm, both arms",
            note=(
                "MJX and the C loop are timed on fewer configurations (n in each entry); their "
                "cost per configuration does not depend on the count. pytorch-kinematics "
                "computes no gravity."
            ),
        ),
    )


if __name__ == "__main__":
    main()
