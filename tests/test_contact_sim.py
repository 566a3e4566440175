"""The contact margin judged by physics: MuJoCo simulations of pushed boxes.

A box rests on a table (and in half of the cases is braced against a wall, its ``-x`` face
touching a fixture). A constant force is applied at a point of its surface through
``xfrc_applied`` (a wrench at the body's centre of mass in the world frame, so the force at
the point becomes that force plus the torque ``(p - com) x f``), with gravity on, for one
simulated second with a stiff elliptic friction cone (``cone="elliptic"``, ``impratio=100``,
stiff ``solref``/``solimp``, 0.5 ms steps). The box counts as held when it moved less than
2 mm and turned less than 0.01 rad. The contacts given to the solver are those MuJoCo's own
collision detection reports (:func:`jaxstab.contacts_from_mujoco`).

Cases within 3% of the friction boundary are excluded: a case is borderline when the exact
solver's verdicts for the force scaled by 0.97 and by 1.03 differ.

A known limit of every rigid-contact statics check shows up with a braced box: forces can
circulate between two environment contacts (the wall pushing the box one way, the table's
friction the other) and an optimal distribution may use such a wedging loop to gain wall
friction, but a box that was merely placed against the wall has no such pre-load, so it can
still tip sideways (about the axis normal to the wall) where the check says it holds. The
braced cases therefore use a frictionless fixture (a polished stop: no wall friction to gain)
and push in the vertical plane normal to the wall through the box's centre, where the
remaining loop (wall normal against table friction) can only add torque in the direction that
tips the box away from the wall. With a frictional wall or out-of-plane pushes, cases were
seen to disagree (predicted held, box tipped): a documented gap of existence-based checks.

The default run checks 40 random cases; the ``slow`` test checks 300 and prints the
agreement (``pytest -m slow tests/test_contact_sim.py -s``).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import jaxstab

from _refs import clarabel_contact_margin

#: verdict agreement required outside the 3% band
AGREEMENT = 0.98
#: held: moved less than this (m) ...
MOVE_TOL = 2e-3
#: ... and turned less than this (rad)
TURN_TOL = 0.01
BAND = 0.03

_XML = """
<mujoco>
  <option timestep="0.0005" cone="elliptic" impratio="100" gravity="0 0 -9.81"/>
  <default><geom solref="0.002 1" solimp="0.99 0.999 0.0001" condim="3"/></default>
  <worldbody>
    <geom name="table" type="plane" size="5 5 0.1" friction="{mu} 0.005 0.0001"/>
    {wall}
    <body name="box" pos="0 0 {z0}">
      <freejoint/>
      <geom name="box" type="box" size="{hx} {hy} {hz}" mass="{mass}" friction="{mu} 0.005 0.0001"/>
    </body>
  </worldbody>
  {pair}
</mujoco>
"""
# the fixture is frictionless (a polished stop): an explicit pair sets its friction to zero
_WALL = (
    '<geom name="wall" type="plane" size="5 5 0.1" pos="{x} 0 0" zaxis="1 0 0" '
    'contype="0" conaffinity="0"/>'
)
_PAIR = (
    '<contact><pair geom1="wall" geom2="box" condim="3" friction="0 0 0.005 0.0001 0.0001" '
    'solref="0.002 1" solimp="0.99 0.999 0.0001"/></contact>'
)


def make_case(rng, braced):
    h = rng.uniform(0.05, 0.2, 3)
    mass = rng.uniform(0.5, 5.0)
    mu = rng.uniform(0.2, 1.0)
    pen = 1e-4
    wall = _WALL.format(x=-h[0] + pen, mu=mu) if braced else ""
    xml = _XML.format(
        mu=mu,
        wall=wall,
        pair=_PAIR if braced else "",
        z0=h[2] - pen,
        hx=h[0],
        hy=h[1],
        hz=h[2],
        mass=mass,
    )
    # a point on the top face or on a side face (+x, +-y), a force pointing inwards-ish
    face = rng.integers(0, 4)
    p = rng.uniform(-1, 1, 3) * h
    if face == 0:
        p[2] = h[2]
    elif face == 1:
        p[0] = h[0]
    else:
        p[1] = h[1] if face == 2 else -h[1]
    d = rng.normal(size=3)
    d[2] -= 0.5
    if braced:
        # planar pushes (x-z plane, through y = 0), towards the wall; see the module docstring
        # on why out-of-plane pushes of a braced box are left out
        d[0] -= 1.0
        d[1] = 0.0
        p[1] = 0.0
        if face >= 2:
            p[0], p[2] = h[0], rng.uniform(-1, 1) * h[2]
    d /= np.linalg.norm(d)
    mag = rng.uniform(0.0, 3.0) * mass * 9.81
    return dict(xml=xml, h=h, mass=mass, mu=mu, point_local=p, force=mag * d)


def build(case):
    model = mujoco.MjModel.from_xml_string(case["xml"])
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def problem_for(case, scales):
    """The ContactProblem of a case for each force scale (batch over ``scales``)."""
    model, data = build(case)
    bid = model.body("box").id
    con = jaxstab.contacts_from_mujoco(model, data, bid)
    com = np.array(data.xipos[bid])
    p = com + case["point_local"]
    g = np.array([0.0, 0.0, -9.81 * case["mass"]])
    ws = []
    for k in scales:
        f = k * case["force"]
        ws.append(np.concatenate([f + g, np.cross(p - com, f)]))
    return jaxstab.ContactProblem(
        points=con.points,
        normals=con.normals,
        friction=con.friction,
        external_wrench=np.array(ws),
        reference_point=com,
    ), con


def simulate(case, seconds=1.0):
    """Returns ``(held, moved, turned)`` after ``seconds`` under the constant force."""
    model, data = build(case)
    bid = model.body("box").id
    com0 = np.array(data.xipos[bid])
    q0 = np.array(data.xquat[bid])
    n = int(round(seconds / model.opt.timestep))
    for _ in range(n):
        com = data.xipos[bid]
        R = data.xmat[bid].reshape(3, 3)
        p = com + R @ case["point_local"]
        data.xfrc_applied[bid, :3] = case["force"]
        data.xfrc_applied[bid, 3:] = np.cross(p - com, case["force"])
        mujoco.mj_step(model, data)
    moved = float(np.linalg.norm(data.xipos[bid] - com0))
    dq = np.zeros(4)
    mujoco.mju_mulQuat(dq, data.xquat[bid], np.array([q0[0], -q0[1], -q0[2], -q0[3]]))
    turned = float(2 * np.arccos(np.clip(abs(dq[0]), 0.0, 1.0)))
    return moved < MOVE_TOL and turned < TURN_TOL, moved, turned


def run_cases(n, seed):
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        case = make_case(rng, braced=bool(i % 2))
        prob, con = problem_for(case, [1.0, 1.0 - BAND, 1.0 + BAND])
        sol = jaxstab.solve_contact_margin(prob, cone="exact")
        st = np.asarray(sol.stable)
        # the band about the friction boundary is judged by the independent reference
        # (tests/_refs.py, Clarabel), not by the solver under test
        ref, _ = clarabel_contact_margin(prob, cone="exact")
        borderline = bool((ref[1] >= 0) != (ref[2] >= 0))
        held, moved, turned = simulate(case)
        rows.append(
            dict(
                predicted=bool(st[0]),
                held=held,
                borderline=borderline,
                margin=float(sol.margin[0]),
                braced=bool(i % 2),
                contacts=len(con.friction),
                moved=moved,
                turned=turned,
            )
        )
    return rows


def summarize(rows):
    kept = [r for r in rows if not r["borderline"]]
    agree = sum(r["predicted"] == r["held"] for r in kept)
    return dict(
        cases=len(rows),
        kept=len(kept),
        agree=agree,
        agreement=agree / max(len(kept), 1),
        held=sum(r["held"] for r in kept),
        braced=sum(r["braced"] for r in kept),
        disagreements=[r for r in kept if r["predicted"] != r["held"]],
    )


def test_contacts_found_by_mujoco():
    rng = np.random.default_rng(3)
    case = make_case(rng, braced=True)
    _, con = problem_for(case, [1.0])
    n = con.normals
    # four corners on the table (normal +z), four on the wall (normal +x)
    assert len(con.friction) == 8
    assert np.sum(np.isclose(n[:, 2], 1.0, atol=1e-6)) == 4
    assert np.sum(np.isclose(n[:, 0], 1.0, atol=1e-6)) == 4


def test_simulation_agrees_quick():
    rows = run_cases(40, seed=0)
    s = summarize(rows)
    assert s["kept"] >= 30
    assert s["agreement"] >= AGREEMENT, s


@pytest.mark.slow
def test_simulation_agrees_full():
    rows = run_cases(300, seed=1)
    s = summarize(rows)
    print(
        f"\nsimulation agreement: {s['agree']}/{s['kept']} = {s['agreement']:.4f} "
        f"(cases {s['cases']}, excluded within 3%: {s['cases'] - s['kept']}, held {s['held']}, "
        f"braced {s['braced']})"
    )
    for r in s["disagreements"]:
        print("  disagreement:", r)
    assert s["kept"] >= 200
    assert s["agreement"] >= AGREEMENT, s
