"""Benchmark: FK + Jacobian + gravity torque of the default dual Panda, both arms, float32, CPU.

Compares, in one run:

* jaxstab (``Robot.kinematics``, the unrolled pure-JAX chain) on ``--n`` configurations;
* MJX: ``jit(vmap(...))`` of ``mjx.kinematics``, ``mjx.com_pos``, ``mjx.jac`` (both tools) and
  ``mjx.com_vel`` + ``mjx.rne`` (gravity = ``qfrc_bias`` at zero velocity) on ``--n-mjx``
  configurations (it is slow on a CPU; per-configuration cost does not depend on the count);
* pytorch-kinematics, batched, FK + Jacobian of each arm's chain from example-robot-data's
  ``panda.urdf`` on ``--n`` configurations (it has no gravity term);
* MuJoCo's C functions in a Python loop on ``--n-c`` configurations.

A "configuration" is one joint vector per arm (14 joints): all numbers are for both arms.
Compile time is the first call (trace + compile + one run); steady state is the best of
``--repeat`` timed calls after it. Writes a JSON file and prints a table.

    python benchmarks/kinematics.py --n 100000 --out benchmarks/results/kinematics.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import sys
import time

import numpy as np


def _cpu_model() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def _version(dist: str) -> str:
  try:
    return importlib.metadata.version(dist)
  except importlib.metadata.PackageNotFoundError:
    return "not installed"


def _timeit(fn, repeat):
  t0 = time.perf_counter()
  fn()
  first = time.perf_counter() - t0
  best = float("inf")
  for _ in range(repeat):
    t0 = time.perf_counter()
    fn()
    best = min(best, time.perf_counter() - t0)
  return first, best


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--n", type=int, default=100_000, help="configurations for jaxstab and pk")
  ap.add_argument("--n-mjx", type=int, default=2_000, help="configurations for MJX")
  ap.add_argument("--n-c", type=int, default=5_000, help="configurations for the MuJoCo C loop")
  ap.add_argument("--repeat", type=int, default=5)
  ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "kinematics.json"))
  ap.add_argument("--skip", default="", help="comma list of peers to skip: mjx,pk,c")
  args = ap.parse_args(argv)
  skip = set(filter(None, args.skip.split(",")))

  import jax
  import jax.numpy as jnp
  import mujoco

  import jaxstab

  left, right = jaxstab.load_dual_arm()
  model = left.model
  lo, hi = left.joint_limits
  rng = np.random.default_rng(0)
  ql = rng.uniform(lo, hi, size=(args.n, 7)).astype(np.float32)
  qr = rng.uniform(lo, hi, size=(args.n, 7)).astype(np.float32)
  rows = []

  # ---------------------------------------------------------------- jaxstab
  f = jax.jit(lambda a, b: (left.kinematics(a), right.kinematics(b)))
  jl, jr = jnp.asarray(ql), jnp.asarray(qr)
  first, best = _timeit(lambda: jax.block_until_ready(f(jl, jr)), args.repeat)
  rows.append(dict(name="jaxstab", n=args.n, compile_s=first - best, us_per_config=best / args.n * 1e6,
                   gravity=True))
  ours = f(jl, jr)

  # ---------------------------------------------------------------- MJX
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
    nm = min(args.n_mjx, args.n)
    ml, mr = jl[:nm], jr[:nm]
    first, best = _timeit(lambda: jax.block_until_ready(g(ml, mr)), max(1, args.repeat // 2))
    res = g(ml, mr)
    err = max(
        float(jnp.max(jnp.abs(a - b))) / max(1.0, float(jnp.max(jnp.abs(b))))
        for arm_o, arm_m in zip(ours, res)
        for a, b in zip((arm_o[0][:nm], arm_o[1][:nm], arm_o[2][:nm], arm_o[3][:nm]), arm_m)
    )
    rows.append(dict(name="mjx", n=nm, compile_s=first - best, us_per_config=best / nm * 1e6,
                     gravity=True, max_rel_err_vs_jaxstab=err))

  # ---------------------------------------------------------------- pytorch-kinematics
  if "pk" not in skip:
    import torch
    import pytorch_kinematics as pk

    dist = importlib.metadata.distribution("example-robot-data")
    urdf = next(str(dist.locate_file(p)) for p in dist.files if str(p).endswith("panda_description/urdf/panda.urdf"))
    with open(urdf, "rb") as fh:
      chain = pk.build_serial_chain_from_urdf(fh.read(), "panda_hand_tcp").to(dtype=torch.float32)
    tl, tr = torch.from_numpy(ql), torch.from_numpy(qr)

    def run_pk():
      with torch.no_grad():
        for t in (tl, tr):
          chain.forward_kinematics(t).get_matrix()
          chain.jacobian(t)

    first, best = _timeit(run_pk, max(1, args.repeat // 2))
    rows.append(dict(name="pytorch_kinematics", n=args.n, compile_s=first - best,
                     us_per_config=best / args.n * 1e6, gravity=False,
                     torch_threads=torch.get_num_threads()))

  # ---------------------------------------------------------------- MuJoCo C loop
  if "c" not in skip:
    d = mujoco.MjData(model)
    nc = min(args.n_c, args.n)
    ia, ib = left.qpos_indices, right.qpos_indices
    va, vb = left.dof_indices, right.dof_indices
    sl, sr = model.site("left_tool").id, model.site("right_tool").id
    jp = np.zeros((3, model.nv))
    jrr = np.zeros((3, model.nv))
    bias = np.zeros(model.nv)
    qld, qrd = ql.astype(np.float64), qr.astype(np.float64)

    def run_c():
      for k in range(nc):
        d.qpos[ia] = qld[k]
        d.qpos[ib] = qrd[k]
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_comVel(model, d)
        for s, v in ((sl, va), (sr, vb)):
          mujoco.mj_jacSite(model, d, jp, jrr, s)
          _ = np.vstack([jp, jrr])[:, v]
          _ = d.site_xpos[s].copy(), d.site_xmat[s].copy()
        mujoco.mj_rne(model, d, 0, bias)
        _ = bias[va], bias[vb]

    t0 = time.perf_counter()
    run_c()
    best = time.perf_counter() - t0
    rows.append(dict(name="mujoco_c_loop", n=nc, compile_s=0.0, us_per_config=best / nc * 1e6, gravity=True))

  ours_us = rows[0]["us_per_config"]
  for r in rows:
    r["speedup_of_jaxstab"] = r["us_per_config"] / ours_us

  info = dict(
      benchmark="kinematics: FK + Jacobian + gravity torque, default dual Panda (both arms), float32",
      config="one configuration = 7 joints per arm, both arms",
      versions=dict(python=sys.version.split()[0], jax=jax.__version__, mujoco=mujoco.__version__,
                    mujoco_mjx=_version("mujoco-mjx"), torch=_version("torch"),
                    pytorch_kinematics=_version("pytorch-kinematics"), numpy=np.__version__),
      device=str(jax.devices()[0]), cpu=_cpu_model(), cpu_count=os.cpu_count(),
      note=("MJX and the C loop are timed on fewer configurations (n in each row); their cost per "
            "configuration does not depend on the count. pytorch-kinematics computes no gravity. "
            "Shared machine: numbers are noisy."),
      results=rows,
  )
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "w") as fh:
    json.dump(info, fh, indent=2)

  print(f"{info['benchmark']}  [{info['cpu']}, jax {jax.__version__}, mujoco {mujoco.__version__}]")
  print(f"{'backend':<20} {'n':>8} {'compile s':>10} {'us/config':>10} {'jaxstab x':>10}  gravity")
  for r in rows:
    print(f"{r['name']:<20} {r['n']:>8d} {r['compile_s']:>10.2f} {r['us_per_config']:>10.3f} "
          f"{r['speedup_of_jaxstab']:>10.1f}  {'yes' if r['gravity'] else 'no'}")
  for r in rows:
    if "max_rel_err_vs_jaxstab" in r:
      print(f"max relative difference jaxstab vs {r['name']}: {r['max_rel_err_vs_jaxstab']:.2e}")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
