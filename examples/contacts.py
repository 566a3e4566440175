"""A board on a table, braced against a fixture, under a drilling force.

The board's bottom face rests on the table (a rectangular patch: its 4 vertices suffice, see
:func:`jaxstab.contact_patch`), its ``-x`` end face bears on a fixture (another patch). A drill
presses down and sideways at a point of the top face; the robot holds nothing here. The
script sweeps the drilling point along the board and prints the contact margin with the
exact cone and the 8-sided pyramid (conservative), and the gradient of the margin with
respect to the drilling point (where to move the hole to gain margin).

    python examples/contacts.py
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxstab

L, Wd, T = 0.6, 0.3, 0.02  # board half-sizes are L/2, Wd/2, T/2 (m)
mass, mu_table, mu_fixture = 3.0, 0.4, 0.3
table = jaxstab.contact_patch(
    center=np.array([0.0, 0.0, 0.0]),
    axes=np.array([[1.0, 0, 0], [0, 1.0, 0]]),
    half_sizes=np.array([L / 2, Wd / 2]),
)
fixture = jaxstab.contact_patch(
    center=np.array([-L / 2, 0.0, T / 2]),
    axes=np.array([[0, 1.0, 0], [0, 0, 1.0]]),
    half_sizes=np.array([Wd / 2, T / 2]),
)
points = jnp.concatenate([table, fixture])
normals = jnp.concatenate(
    [jnp.tile(jnp.array([0.0, 0, 1]), (4, 1)), jnp.tile(jnp.array([1.0, 0, 0]), (4, 1))]
)
friction = jnp.concatenate([jnp.full(4, mu_table), jnp.full(4, mu_fixture)])
com = jnp.array([0.0, 0.0, T / 2])
drill = jnp.array([-60.0, 25.0, -80.0])  # N: pushes towards the fixture, sideways and down


def margin(x, cone="exact"):
    p = jnp.array([x[0], x[1], T])
    wrench = jnp.concatenate([drill + jnp.array([0, 0, -9.81 * mass]), jnp.cross(p - com, drill)])
    prob = jaxstab.ContactProblem(points, normals, friction, wrench, com)
    return jaxstab.solve_contact_margin(prob, cone=cone).margin


print(" x (m)   y (m)   exact   pyramid   d margin / d (x, y)")
for x in np.linspace(-0.25, 0.25, 6):
    for y in (-0.1, 0.1):
        pt = jnp.array([x, y])
        g = jax.grad(margin)(pt)
        print(
            f"{x:6.2f} {y:7.2f} {float(margin(pt)):8.4f} {float(margin(pt, 'pyramid')):8.4f}   "
            f"({float(g[0]):+.3f}, {float(g[1]):+.3f})"
        )
