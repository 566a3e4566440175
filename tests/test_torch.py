"""The PyTorch bridge (``jaxstab.torch``) and robots from pytorch-kinematics chains.

References: the margins against HiGHS (scipy) and Clarabel built from the raw arrays
(``tests/_refs.py``); the torch gradients against central finite differences
(``torch.autograd.gradcheck`` in float64) and against JAX's own ``jax.grad``; the robots' FK
and Jacobians against ``pytorch_kinematics`` itself, their gravity torques against MuJoCo C
(``qfrc_bias``) on the URDF's own model.
"""

import dataclasses
import functools
import importlib.metadata
import xml.etree.ElementTree as ET

import jax
import mujoco
import numpy as np
import pytest
import torch

import pytorch_kinematics as pk  # noqa: E402

# pytorch-kinematics 0.10 looks MuJoCo's joint types up by enum member, and this mujoco
# gives plain integers: its MJCF reader needs the integer codes too.
pk.mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk.mjcf.JOINT_TYPE_MAP.items()}

import jaxstab  # noqa: E402
import jaxstab.torch as jt  # noqa: E402
from jaxstab.torch import _convert  # noqa: E402
from _refs import _scipy_margins, clarabel_contact_margin  # noqa: E402

# The exact LP margin against HiGHS (both float64, optimal vertices): round-off.
LP_TOL = 1e-8
# The contact margin (native kernel, tolerance 1e-8 on the duality gap) against Clarabel.
CONTACT_TOL = 1e-6
# torch's gradient against JAX's: the same numbers computed through DLPack, so only the
# product with the incoming gradient's round-off separates them.
SAME_TOL = 1e-12
# gradcheck: central differences with eps 1e-6 in float64 on margins of order 1 whose
# second derivatives are of order 1 / temperature (smooth margin, T = 0.05): truncation
# error about eps^2 / T, round-off about 1e-16 / eps.
GC_EPS, GC_ATOL, GC_RTOL = 1e-6, 1e-5, 1e-4
# pytorch-kinematics parses URDF origins in float32 (see test_kinematics.py's PK_TOL): the
# robot built from its chain reads those same numbers, so FK and Jacobians agree to
# round-off, but a rotation read back through a quaternion is re-orthonormalized: 1e-6.
PK_TOL = 1e-6
# Gravity torques against MuJoCo on the URDF: the inertials go through pytorch-kinematics'
# float32 parse of the origins as above: 1e-5 N·m on torques of tens of N·m.
GRAVITY_TOL = 1e-5

GRASP_FIELDS = [f.name for f in dataclasses.fields(jaxstab.GraspProblem)]


@pytest.fixture(autouse=True)
def _float64_on():
    """float64 in JAX for each test of this module (restored after it: the test modules may
    share a process, and none may leave float64 on for the others)."""
    before = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)


def torch_problem(p, dtype=torch.float64, grad=()):
    kw = {}
    for f in GRASP_FIELDS:
        v = getattr(p, f)
        if v is not None:
            t = torch.tensor(np.asarray(v), dtype=dtype)
            kw[f] = t.requires_grad_() if f in grad else t
    return jaxstab.GraspProblem(**kw)


@functools.lru_cache(maxsize=None)
def grasp_numpy(batch=6, seed=0):
    return jaxstab.testing.random_grasp_problems(seed, batch)


# ------------------------------------------------------------------------------ the margins


def test_solve_margin_matches_highs_and_jax_gradient():
    p = grasp_numpy()
    tp = torch_problem(p, grad=GRASP_FIELDS)
    sol = jt.solve_margin(tp)
    assert isinstance(sol.margin, torch.Tensor) and sol.margin.dtype == torch.float64
    np.testing.assert_allclose(
        sol.margin.detach().numpy(), _scipy_margins(p, range(6)), atol=LP_TOL
    )
    assert sol.status.dtype == torch.int32 and sol.stable.dtype == torch.bool
    assert not sol.wrenches.requires_grad and not sol.torques.requires_grad
    weights = torch.linspace(0.5, 2.0, 6, dtype=torch.float64)
    (sol.margin * weights).sum().backward()
    g = jax.grad(lambda q: (jaxstab.solve_margin(q).margin * np.asarray(weights)).sum())(p)
    for f in GRASP_FIELDS:
        np.testing.assert_allclose(
            getattr(tp, f).grad.numpy(), np.asarray(getattr(g, f)), atol=SAME_TOL, err_msg=f
        )


def test_smooth_margin_gradcheck_with_broadcast_fields():
    p = grasp_numpy()
    # torque limits and the wrench box shared by the batch: their gradient sums over it
    tp = dataclasses.replace(
        torch_problem(p),
        torque_hi=torch.tensor(np.asarray(p.torque_hi)[0]),
        wrench_lo=torch.tensor(np.asarray(p.wrench_lo)[0]),
    )
    names = ["grasp_matrix", "jacobian_t", "torque_hi", "wrench_lo", "external_wrench"]
    names.append("torque_offset")

    def f(*xs):
        return jt.smooth_margin(dataclasses.replace(tp, **dict(zip(names, xs))), 0.05)

    inputs = tuple(getattr(tp, n).clone().requires_grad_() for n in names)
    assert torch.autograd.gradcheck(f, inputs, eps=GC_EPS, atol=GC_ATOL, rtol=GC_RTOL)


def test_solve_margin_gradcheck_where_smooth():
    # the LP's value is smooth (linear) in the external wrench near a unique vertex
    p = grasp_numpy()
    tp = torch_problem(p)

    def f(w):
        return jt.solve_margin(dataclasses.replace(tp, external_wrench=w)).margin

    w = tp.external_wrench.clone().requires_grad_()
    assert torch.autograd.gradcheck(f, (w,), eps=GC_EPS, atol=GC_ATOL, rtol=GC_RTOL)


def contact_torch(kw, dtype=torch.float64, grad=()):
    return jaxstab.ContactProblem(
        **{
            k: torch.tensor(v, dtype=dtype).requires_grad_(k in grad)
            for k, v in kw.items()
            if v is not None
        }
    )


def test_contact_margin_matches_clarabel_and_gradcheck():
    kw = jaxstab.testing.random_contact_problems(np.random.default_rng(3), 4, grips=1)
    tc = contact_torch(kw)
    sol = jt.solve_contact_margin(tc)
    ref, _ = clarabel_contact_margin(jaxstab.ContactProblem(**kw))
    np.testing.assert_allclose(sol.margin.numpy(), ref, atol=CONTACT_TOL)
    assert sol.forces.shape == (4, kw["points"].shape[1], 3)

    def f(w, mu):
        return jt.solve_contact_margin(
            dataclasses.replace(tc, external_wrench=w, friction=mu)
        ).margin

    inputs = (tc.external_wrench.clone().requires_grad_(), tc.friction.clone().requires_grad_())
    # the native kernel stops at a duality gap of 1e-8: differences of the margin at eps
    # 1e-4 carry 1e-8 / 1e-4 of noise, within atol 1e-3 of derivatives of order one
    assert torch.autograd.gradcheck(f, inputs, eps=1e-4, atol=1e-3, rtol=1e-2)


def test_float32_and_batch_shapes_round_trip():
    p = jaxstab.testing.random_grasp_problems(1, 6, dtype=np.float32)
    fields = {f: getattr(p, f) for f in GRASP_FIELDS}
    # a (2, 3) batch, the torque limits shared as (n,)
    kw = {
        f: torch.tensor(np.asarray(v)).reshape((2, 3) + np.shape(v)[1:]) for f, v in fields.items()
    }
    kw["torque_lo"] = kw["torque_lo"][0, 0]
    kw["torque_hi"] = kw["torque_hi"][0, 0]
    kw["grasp_matrix"].requires_grad_()
    sol = jt.solve_margin(jaxstab.GraspProblem(**kw))
    for x, shape, dtype in [
        (sol.margin, (2, 3), torch.float32),
        (sol.wrenches, (2, 3, 12), torch.float32),
        (sol.torques, (2, 3, 14), torch.float32),
        (sol.status, (2, 3), torch.int32),
        (sol.stable, (2, 3), torch.bool),
    ]:
        assert x.shape == shape and x.dtype == dtype and x.device.type == "cpu"
    sol.margin.sum().backward()
    assert kw["grasp_matrix"].grad.shape == (2, 3, 6, 12)
    assert kw["grasp_matrix"].grad.dtype == torch.float32
    jp = jaxstab.GraspProblem(**{f: np.asarray(v.detach()) for f, v in kw.items()})
    ref = jaxstab.solve_margin(jp)
    # (the gradient path runs the jitted kernel, the eager call the host one: both float64 inside)
    np.testing.assert_allclose(sol.margin.detach().numpy(), np.asarray(ref.margin), atol=1e-6)


def test_non_contiguous_tensors_are_copied():
    p = grasp_numpy()
    tp = torch_problem(p)
    # a transposed copy transposed back, and a slice with a step: not contiguous
    g_t = tp.grasp_matrix.transpose(-1, -2).contiguous().transpose(-1, -2)
    wide = torch.zeros(6, 12, dtype=torch.float64)
    wide[:, ::2] = tp.external_wrench
    w_step = wide[:, ::2]
    assert not g_t.is_contiguous() and not w_step.is_contiguous()
    sol = jt.solve_margin(dataclasses.replace(tp, grasp_matrix=g_t, external_wrench=w_step))
    np.testing.assert_array_equal(sol.margin.numpy(), jt.solve_margin(tp).margin.numpy())


def test_contiguous_cpu_tensors_cross_without_copy():
    t = torch.randn(5, 6, dtype=torch.float64)
    a = _convert.to_jax("x", t)
    assert a.unsafe_buffer_pointer() == t.data_ptr()
    back = _convert.to_torch(a, torch.device("cpu"))
    assert back.data_ptr() == t.data_ptr()


# ------------------------------------------------------------------------------ bad input


def test_bad_input_names_the_field():
    tp = torch_problem(grasp_numpy())
    with pytest.raises(ValueError, match="torque_hi: requires_grad on dtype torch.float16"):
        jt.solve_margin(dataclasses.replace(tp, torque_hi=tp.torque_hi.half().requires_grad_()))
    with pytest.raises(ValueError, match="jacobian_t: expected dtype torch.float64"):
        jt.solve_margin(dataclasses.replace(tp, jacobian_t=tp.jacobian_t.float()))
    with pytest.raises(ValueError, match="wrench_hi: every tensor of one problem must be on"):
        jt.solve_margin(dataclasses.replace(tp, wrench_hi=tp.wrench_hi.to("meta")))
    with pytest.raises(ValueError, match="external_wrench: expected a dense"):
        jt.solve_margin(dataclasses.replace(tp, external_wrench=tp.external_wrench.to_sparse()))
    with pytest.raises(ValueError, match="grasp_matrix: expected a torch.Tensor"):
        jt.solve_margin(dataclasses.replace(tp, grasp_matrix=np.asarray(tp.grasp_matrix)))
    with pytest.raises(ValueError, match="external_wrench: expected a float32 or float64"):
        jt.solve_margin(
            dataclasses.replace(tp, external_wrench=tp.external_wrench.to(torch.complex128))
        )
    with pytest.raises(ValueError, match="problem: expected a jaxstab.GraspProblem"):
        jt.solve_margin({"grasp_matrix": tp.grasp_matrix})
    with pytest.raises(ValueError, match="temperature"):
        jt.smooth_margin(tp, 0.0)
    # jaxstab's own checks come through: NaN in a field
    bad = tp.external_wrench.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="external_wrench"):
        jt.solve_margin(dataclasses.replace(tp, external_wrench=bad))


def test_integer_tensors_are_cast():
    p = grasp_numpy()
    tp = torch_problem(p)
    hi = torch.full_like(tp.torque_hi, 50.0)
    sol = jt.solve_margin(
        dataclasses.replace(tp, torque_hi=hi.to(torch.int64), torque_lo=(-hi).to(torch.int32))
    )
    ref = jt.solve_margin(dataclasses.replace(tp, torque_hi=hi, torque_lo=-hi))
    np.testing.assert_array_equal(sol.margin.numpy(), ref.margin.numpy())
    assert sol.margin.dtype == torch.float64
    # torch itself refuses requires_grad on an integer tensor
    with pytest.raises(RuntimeError):
        hi.to(torch.int64).requires_grad_()


def test_float64_needs_jax_x64():
    tp = torch_problem(grasp_numpy())
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="jax_enable_x64"):
            jt.solve_margin(tp)
    finally:
        jax.config.update("jax_enable_x64", True)


# ------------------------------------------------------------------------------ compile, GPU


def test_torch_compile_fullgraph():
    p = grasp_numpy()
    tp = torch_problem(p)

    def objective(G, w):
        q = dataclasses.replace(tp, grasp_matrix=G, external_wrench=w)
        return jt.smooth_margin(q, 0.05).sum() + jt.solve_margin(q).margin.sum()

    compiled = torch.compile(objective, fullgraph=True)
    args = [tp.grasp_matrix.clone().requires_grad_(), tp.external_wrench.clone().requires_grad_()]
    value = compiled(*args)
    value.backward()
    grads = [a.grad.clone() for a in args]
    for a in args:
        a.grad = None
    eager = objective(*args)
    eager.backward()
    # (inductor may sum in another order)
    torch.testing.assert_close(value.detach(), eager.detach(), atol=SAME_TOL, rtol=0)
    for g, a in zip(grads, args):
        torch.testing.assert_close(g, a.grad, atol=SAME_TOL, rtol=0)


def test_torch_compile_fullgraph_contact():
    kw = jaxstab.testing.random_contact_problems(np.random.default_rng(4), 3, grips=1)
    tc = contact_torch(kw)

    def objective(w):
        return jt.solve_contact_margin(dataclasses.replace(tc, external_wrench=w)).margin.sum()

    w = tc.external_wrench.clone().requires_grad_()
    value = torch.compile(objective, fullgraph=True)(w)
    value.backward()
    grad = w.grad.clone()
    w.grad = None
    eager = objective(w)
    eager.backward()
    torch.testing.assert_close(value.detach(), eager.detach(), atol=SAME_TOL, rtol=0)
    torch.testing.assert_close(grad, w.grad, atol=SAME_TOL, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_tensors_round_trip():
    p = grasp_numpy()
    tp = torch_problem(p, grad=("grasp_matrix",))
    cuda = jaxstab.GraspProblem(
        **{
            f: getattr(tp, f).detach().cuda().requires_grad_(getattr(tp, f).requires_grad)
            for f in GRASP_FIELDS
        }
    )
    sol = jt.smooth_margin(cuda, 0.05)
    assert sol.device.type == "cuda"
    sol.sum().backward()
    ref = jt.smooth_margin(tp, 0.05)
    ref.sum().backward()
    # the GPU runs the JAX kernel (or the host, with a CPU-only JAX): the same margin to
    # the smooth solver's tolerance
    torch.testing.assert_close(sol.cpu(), ref.detach(), atol=1e-7, rtol=0)
    torch.testing.assert_close(
        cuda.grasp_matrix.grad.cpu(), tp.grasp_matrix.grad, atol=1e-6, rtol=0
    )


# ------------------------------------------------------------------------------ grasp_margin


def test_grasp_margin_gradient_equals_jax():
    scene = jaxstab.scenes.dual_arm_board()
    cands = scene.sample_candidates(3, jax.random.PRNGKey(0))
    params = jaxstab.GraspParams.from_candidates(scene, cands)
    grip = torch.tensor(np.asarray(params.grip), requires_grad=True)
    q = [torch.tensor(np.asarray(x)) for x in params.q]
    m = jt.grasp_margin(scene, jaxstab.GraspParams(grip=grip, q=q), smooth=0.02)
    weights = torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64)
    (m * weights).sum().backward()
    ref = lambda p: jaxstab.grasp_margin(scene, p, smooth=0.02)
    np.testing.assert_allclose(m.detach().numpy(), np.asarray(ref(params)), atol=SAME_TOL)
    g = jax.grad(lambda p: (ref(p) * np.asarray(weights)).sum())(params)
    np.testing.assert_allclose(grip.grad.numpy(), np.asarray(g.grip), atol=1e-10)
    with pytest.raises(ValueError, match="q: expected 2 tensors"):
        jt.grasp_margin(scene, jaxstab.GraspParams(grip=grip, q=q[:1]))


# ------------------------------------------------------------------------------ pk chains

ROBOTS = {
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "ee_link"),
    "kinova": ("kinova_description/robots/kinova.urdf", "j2s6s200_end_effector"),
}


@functools.lru_cache(maxsize=None)
def erd_path(suffix: str) -> str:
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files:
        if str(f).replace("\\", "/").endswith(suffix):
            return str(dist.locate_file(f))
    raise FileNotFoundError(suffix)


def random_q(robot, n, seed):
    lo, hi = robot.joint_limits
    return np.random.default_rng(seed).uniform(
        np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (n, robot.dof)
    )


def check_against_chain(robot, chain, qs, name):
    th = torch.tensor(qs, dtype=torch.float64)
    mat = chain.forward_kinematics(th).get_matrix().numpy()
    jac_pk = chain.jacobian(th).numpy()
    pos, rot = robot.fk(qs)
    np.testing.assert_allclose(np.asarray(pos), mat[:, :3, 3], atol=PK_TOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(rot), mat[:, :3, :3], atol=PK_TOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(robot.jacobian(qs)), jac_pk, atol=PK_TOL, err_msg=name)


@pytest.mark.parametrize("name", list(ROBOTS))
def test_robot_from_urdf_chain_matches_pytorch_kinematics(name):
    suffix, tool = ROBOTS[name]
    with open(erd_path(suffix), "rb") as f:
        chain = pk.build_serial_chain_from_urdf(f.read(), tool).to(dtype=torch.float64)
    robot = jaxstab.Robot.from_pytorch_kinematics(chain)
    assert robot.joint_names == tuple(chain.get_joint_parameter_names())
    assert robot.tool == tool and not robot.has_masses
    lo, hi = robot.joint_limits
    pk_lo, pk_hi = chain.get_joint_limits()
    np.testing.assert_allclose(lo, pk_lo, atol=1e-6)
    np.testing.assert_allclose(hi, pk_hi, atol=1e-6)
    check_against_chain(robot, chain, random_q(robot, 64, seed=11), name)
    # the URDF's effort limits
    efforts = [
        float(j.find("limit").get("effort"))  # type: ignore[union-attr]
        for j in ET.parse(erd_path(suffix)).getroot().findall("joint")
        if j.get("name") in robot.joint_names
    ]
    assert sorted(robot.torque_limits[1]) == sorted(efforts)


def test_robot_from_mjcf_chain_matches_the_shipped_arm():
    # the shipped dual-arm MJCF through pytorch-kinematics' MJCF reader, tool a site
    with open(jaxstab.kinematics.robot.default_dual_arm_path()) as f:
        xml = f.read()
    left, _ = jaxstab.load_dual_arm()
    chain = pk.build_serial_chain_from_mjcf(xml, "left_tool").to(dtype=torch.float64)
    robot = jaxstab.Robot.from_pytorch_kinematics(chain, torque_limits=left.torque_limits)
    qs = random_q(left, 32, seed=12)
    check_against_chain(robot, chain, qs, "dual_panda left")
    # and the arm loaded by MuJoCo from the same file, to pytorch-kinematics' float32 parse
    np.testing.assert_allclose(np.asarray(robot.fk(qs)[0]), np.asarray(left.fk(qs)[0]), atol=PK_TOL)
    np.testing.assert_allclose(
        np.asarray(robot.jacobian(qs)), np.asarray(left.jacobian(qs)), atol=PK_TOL
    )


def urdf_masses(path):
    out = {}
    for link in ET.parse(path).getroot().iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        origin = inertial.find("origin")
        com = (
            [0.0, 0.0, 0.0]
            if origin is None
            else [float(x) for x in origin.get("xyz", "0 0 0").split()]
        )
        out[link.get("name")] = (float(inertial.find("mass").get("value")), com)
    return out


def test_gravity_with_masses_matches_mujoco_and_errors_without():
    path = erd_path(ROBOTS["panda"][0])
    with open(path, "rb") as f:
        data = f.read()
    # the whole tree (fingers included: they load the wrist), the tool named
    chain = pk.build_chain_from_urdf(data).to(dtype=torch.float64)
    robot = jaxstab.Robot.from_pytorch_kinematics(
        chain, tool="panda_hand", masses=urdf_masses(path)
    )
    assert robot.has_masses
    ref = jaxstab.Robot.from_file(path, tool="panda_hand")  # MuJoCo's own model of the URDF
    qs = random_q(robot, 16, seed=13)
    m = ref.model
    d = mujoco.MjData(m)
    expect = []
    for q in qs:
        d.qpos[:] = m.qpos0
        d.qpos[ref.qpos_indices] = q
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        expect.append(d.qfrc_bias[ref.dof_indices].copy())
    np.testing.assert_allclose(np.asarray(robot.gravity_torque(qs)), expect, atol=GRAVITY_TOL)

    bare = jaxstab.Robot.from_pytorch_kinematics(chain, tool="panda_hand")
    with pytest.raises(ValueError, match="gravity: this robot was built from a pytorch_kinematics"):
        bare.gravity_torque(qs)
    with pytest.raises(ValueError, match="tool: expected the name of a frame"):
        jaxstab.Robot.from_pytorch_kinematics(chain)
    with pytest.raises(ValueError, match="masses: no frame named 'nope'"):
        jaxstab.Robot.from_pytorch_kinematics(chain, tool="panda_hand", masses={"nope": 1.0})
    with pytest.raises(ValueError, match="tool: no body or site named 'nope'"):
        jaxstab.Robot.from_pytorch_kinematics(chain, tool="nope")


def test_scene_with_gravity_needs_masses():
    with open(jaxstab.kinematics.robot.default_dual_arm_path()) as f:
        xml = f.read()
    base = jaxstab.scenes.dual_arm_board()
    arms = []
    for side, arm in zip(("left", "right"), base.arms):
        chain = pk.build_serial_chain_from_mjcf(xml, f"{side}_tool").to(dtype=torch.float64)
        arms.append(jaxstab.Robot.from_pytorch_kinematics(chain, torque_limits=arm.torque_limits))
    with pytest.raises(ValueError, match=r"arms\[0\]: gravity=True needs the arm's masses"):
        base.replace(arms=tuple(arms))
    scene = base.replace(arms=tuple(arms), gravity=False)
    cands = scene.sample_candidates(4, jax.random.PRNGKey(1))
    ref = base.replace(gravity=False)
    np.testing.assert_allclose(
        np.asarray(
            jaxstab.solve_margin(scene.grasp_problems(cands, scene.default_operation())).margin
        ),
        np.asarray(jaxstab.solve_margin(ref.grasp_problems(cands, ref.default_operation())).margin),
        atol=1e-9,
    )


def test_import_jaxstab_leaves_torch_alone():
    import subprocess
    import sys

    code = (
        "import sys, jaxstab; assert 'torch' not in sys.modules; "
        "jaxstab.torch.solve_margin; assert 'torch' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
