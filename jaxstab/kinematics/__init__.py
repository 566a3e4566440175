"""Robot models: loading (URDF/MJCF through MuJoCo), the unrolled kinematic chain, the MJX
backend, batched inverse kinematics."""
