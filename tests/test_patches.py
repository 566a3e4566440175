"""``contacts_from_mujoco``: touching contacts within a stated gap, and the friction rule the
caller states, against MuJoCo's own contacts and the geoms' own coefficients."""

import mujoco
import numpy as np
import pytest

import jaxstab
from jaxstab import ContactProblem, solve_contact_margin

TABLE_MU = 0.4  # the table's and the fixture's friction; the box keeps MuJoCo's default, 1.0
BOX_H = np.array([0.1, 0.08, 0.05])  # the box's half extents (m)


def box_scene(lift=0.0, fixture_gap=0.0, box_friction=None):
    """A box resting on a table top (z = 0) against a fixture box on its -x side, ``lift``
    (m) above the table and ``fixture_gap`` (m) from the fixture; distance 0 for both by
    default."""
    bf = "" if box_friction is None else f' friction="{box_friction} 0.005 0.0001"'
    hx, hy, hz = BOX_H
    xml = f"""<mujoco><worldbody>
      <geom name="table" type="box" pos="0 0 -0.05" size="1 1 0.05" friction="{TABLE_MU} 0.005 0.0001"/>
      <geom name="fixture" type="box" pos="{-hx - 0.05 - fixture_gap} 0 0.1" size="0.05 0.3 0.1"
            friction="{TABLE_MU} 0.005 0.0001"/>
      <body name="box" pos="0 0 {hz + lift}"><freejoint/>
        <geom name="box" type="box" size="{hx} {hy} {hz}" mass="1.5"{bf}/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _against(con, model, name):
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    return con.geoms[:, 1] == gid


def test_touching_contacts_at_distance_zero():
    model, data = box_scene()
    # MuJoCo's own pass, margins 0, finds no box-fixture contact at distance exactly 0
    own = [(int(c.geom1), int(c.geom2)) for c in data.contact[: data.ncon] if c.dist <= 0.0]
    fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "fixture")
    assert not any(fid in g for g in own)
    n_before, margins = data.ncon, model.geom_margin.copy()
    con = jaxstab.contacts_from_mujoco(model, data, "box")
    on_table, on_fixture = _against(con, model, "table"), _against(con, model, "fixture")
    assert on_table.sum() >= 4 and on_fixture.sum() >= 4
    np.testing.assert_allclose(con.distances, 0.0, atol=1e-9)
    np.testing.assert_allclose(
        con.normals[on_table], np.tile([0, 0, 1.0], (on_table.sum(), 1)), atol=1e-9
    )
    np.testing.assert_allclose(
        con.normals[on_fixture], np.tile([1.0, 0, 0], (on_fixture.sum(), 1)), atol=1e-9
    )
    # the points lie on the box's bottom face and on its -x face
    np.testing.assert_allclose(con.points[on_table, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(con.points[on_fixture, 0], -BOX_H[0], atol=1e-9)
    # the caller's data and model are left as they were
    assert data.ncon == n_before
    np.testing.assert_array_equal(model.geom_margin, margins)
    # a box braced this way holds a push towards the fixture
    w = np.array([-5.0, 0.0, -1.5 * 9.81, 0.0, 0.0, 0.0])
    prob = con.problem(w, reference_point=np.array(data.xipos[1]))
    assert bool(solve_contact_margin(prob).stable)


def test_gap():
    model, data = box_scene(lift=5e-4, fixture_gap=5e-3)
    con = jaxstab.contacts_from_mujoco(model, data, "box", gap=1e-3)
    assert _against(con, model, "table").sum() >= 4
    assert not _against(con, model, "fixture").any()  # 5 mm away: beyond the gap
    np.testing.assert_allclose(con.distances, 5e-4, atol=1e-9)
    con = jaxstab.contacts_from_mujoco(model, data, "box", gap=1e-2)
    assert _against(con, model, "fixture").sum() >= 4
    np.testing.assert_allclose(con.distances[_against(con, model, "fixture")], 5e-3, atol=1e-9)
    assert jaxstab.contacts_from_mujoco(model, data, "box", gap=1e-4).points.shape == (0, 3)
    # None: exactly the contacts of the caller's own pass
    mine = jaxstab.contacts_from_mujoco(model, data, "box", gap=None)
    assert mine.points.shape[0] == sum(
        1
        for c in data.contact[: data.ncon]
        if 1 in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2])
    )
    for bad in (-1e-3, float("nan"), "1mm"):
        with pytest.raises(ValueError, match="gap: expected"):
            jaxstab.contacts_from_mujoco(model, data, "box", gap=bad)


def test_friction_rules():
    model, data = box_scene()
    box_mu = float(
        model.geom_friction[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "box"), 0]
    )
    assert box_mu == 1.0  # MuJoCo's default
    default = jaxstab.contacts_from_mujoco(model, data, "box")
    np.testing.assert_allclose(default.friction, TABLE_MU)  # "min": the lower of the two geoms'
    env = jaxstab.contacts_from_mujoco(model, data, "box", friction="environment")
    np.testing.assert_allclose(env.friction, TABLE_MU)
    obj = jaxstab.contacts_from_mujoco(model, data, "box", friction="object")
    np.testing.assert_allclose(obj.friction, box_mu)
    mj = jaxstab.contacts_from_mujoco(model, data, "box", friction="mujoco")
    np.testing.assert_allclose(mj.friction, max(box_mu, TABLE_MU))  # MuJoCo combines by max
    val = jaxstab.contacts_from_mujoco(model, data, "box", friction=0.25)
    np.testing.assert_allclose(val.friction, 0.25)
    # with a box of lower friction, "min" and "object" give the box's
    model2, data2 = box_scene(box_friction=0.2)
    np.testing.assert_allclose(jaxstab.contacts_from_mujoco(model2, data2, "box").friction, 0.2)
    np.testing.assert_allclose(
        jaxstab.contacts_from_mujoco(model2, data2, "box", friction="environment").friction,
        TABLE_MU,
    )
    for bad in (-0.1, "max", float("inf")):
        with pytest.raises(ValueError, match="friction: expected"):
            jaxstab.contacts_from_mujoco(model, data, "box", friction=bad)


def test_contact_problem_from_touching_contacts_matches_the_geoms_friction():
    # a box on the table (no fixture in reach) pushed sideways: it holds exactly while the push
    # is below mu m g, with the table's mu (0.4), not MuJoCo's combined 1.0
    model, data = box_scene(fixture_gap=0.5)
    con = jaxstab.contacts_from_mujoco(model, data, "box")
    com = np.array(data.xipos[1])
    g = 1.5 * 9.81
    margins = []
    for k in (0.9, 1.1):  # fractions of the friction limit, push through the centre of mass
        w = np.array([k * TABLE_MU * g, 0.0, -g, 0.0, 0.0, 0.0])
        margins.append(float(solve_contact_margin(ContactProblem(
            con.points, con.normals, con.friction, w, reference_point=com
        )).margin))  # fmt: skip
    assert margins[0] > 0 > margins[1]


def test_explicit_pair_keeps_its_own_friction_and_gap():
    # a frictionless stop written as an explicit <pair> (its geom collides only through it),
    # touching the box at distance 0
    hx, hy, hz = BOX_H
    xml = f"""<mujoco><worldbody>
      <geom name="table" type="box" pos="0 0 -0.05" size="1 1 0.05" friction="{TABLE_MU} 0.005 0.0001"/>
      <geom name="stop" type="box" pos="{-hx - 0.05} 0 0.1" size="0.05 0.3 0.1" contype="0"
            conaffinity="0"/>
      <body name="box" pos="0 0 {hz}"><freejoint/><geom name="box" type="box" size="{hx} {hy} {hz}"/></body>
    </worldbody><contact><pair geom1="stop" geom2="box" friction="0 0 0.005 0.0001 0.0001"/></contact>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for rule in ("min", "environment", "object", "mujoco"):
        con = jaxstab.contacts_from_mujoco(model, data, "box", friction=rule)
        stop = _against(con, model, "stop")
        assert stop.sum() >= 4, rule
        np.testing.assert_allclose(con.friction[stop], 0.0)
    np.testing.assert_allclose(
        jaxstab.contacts_from_mujoco(model, data, "box", friction=0.3).friction, 0.3
    )
