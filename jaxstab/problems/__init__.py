"""The problems: the grasp LP's data, contact problems and contact regions, operations, scenes
and candidate grasps (and the LPs they pose)."""
