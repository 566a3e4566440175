"""Gradients of the stability margin with respect to where the drill presses and where the
grips sit (docs/gradients.md).

    python examples/gradients.py

1. Sample candidate grasps of the default scene (two Pandas holding a board, a drill pressing
   into its top face) and pick a near miss.
2. ``jax.grad`` of :func:`jaxstab.grasp_margin` with respect to the grips' parameters on their
   faces (``GraspParams.grip``: position along the face and roll; the arms follow by IK) and
   to the drill (the operation's ``point``, ``axis``, ``magnitude``, ``half_angle``).
3. A few steps of gradient ascent on the grips (smooth margin), then the exact margin of the
   result, checked by ``jaxstab.screen``.
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxstab

scene = jaxstab.scenes.dual_arm_board()
drill = scene.default_operation()
cands = scene.sample_candidates(32, jax.random.PRNGKey(0))
margins = jaxstab.screen(scene, cands, drill, progress=False).margin
j = int(np.argmax(np.where(margins < 0, margins, -np.inf)))  # the closest near miss
params = jaxstab.GraspParams.from_candidates(scene, cands[j : j + 1])
print(f"candidate {j}: margin {margins[j]:+.4f}")

# --- 2. the gradient with respect to the grips and the drill
margin = lambda p, op: jaxstab.grasp_margin(scene, p, op).sum()
g_grips, g_drill = jax.grad(margin, argnums=(0, 1))(params, drill)
np.set_printoptions(precision=4, suppress=True)
print("d margin / d drill point (board frame, per m):", np.asarray(g_drill.point))
print("d margin / d drill magnitude (per N):        ", float(g_drill.magnitude))
for i, name in enumerate(("left", "right")):
    a, b, roll = np.asarray(g_grips.grip[0, i])
    print(f"d margin / d {name} grip: along the face {a:+.4f} /m, roll {roll:+.4f} /rad")

# --- 3. gradient ascent on the grips (the smooth margin: informative where the exact one
# has a kink): normalized steps, clipped to the faces, the best iterate kept; the postures
# follow the grips, each step's IK warm-started from the last one.
step = jax.jit(
    jax.value_and_grad(lambda p: jaxstab.grasp_margin(scene, p, drill, smooth=0.01).sum())
)
posture = jax.jit(lambda p: jaxstab.grasp_margin(scene, p, drill, return_info=True)[1].q)
best, best_value = params, -np.inf
for it in range(40):
    value, g = step(params)
    if float(value) > best_value:
        best, best_value = params, float(value)
    lr = 0.01 * 0.95**it
    grip = params.grip + lr * g.grip / (jnp.linalg.norm(g.grip) + 1e-12)
    params = jaxstab.GraspParams(grip=grip, q=posture(params)).clip_to_faces(scene)
    if it % 10 == 0:
        print(f"step {it:2d}: smooth margin {float(value):+.4f}")

exact, info = jaxstab.grasp_margin(scene, best, drill, return_info=True)
check = jaxstab.screen(scene, info.to_candidates(), drill, progress=False).margin
print(
    f"best: exact margin {float(exact[0]):+.4f} (screen: {check[0]:+.4f}), physical "
    f"(IK converged, within limits, on the faces): {bool(info.ok[0])}"
)
