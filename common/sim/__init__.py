"""The simulated world: the occupancy-grid encoding, the object sets, the PyBullet finger, the env.

`grid` (cell codes, moves, shapes) is the vocabulary every other room speaks and imports nothing;
`objects` holds the object sets, made of `polygons` from `reference_objects` (the authors'
meshes) or `generated_objects` (the seeded generator), and `object_files` builds and caches the
meshes and URDFs PyBullet loads; `world` is one PyBullet finger among objects;
`env` is the gymnasium env and its vectorised form over `world`; `pose` is the record of a pose
estimate and its errors against the env's pose (yaw modulo each polygon's rotational symmetry).

May import: `common.config` and modules of this room. Never torch networks, agents, transport.
"""
