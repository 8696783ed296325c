"""Neural networks: the torch explorer and discriminator architectures, their numpy incremental
form for the actor (same outputs, far cheaper per step), and checkpoints and weight bytes.

May import: `common.config`, `common.registry` (the architecture names), `common.files`,
`common.sim` (the grid encoding) and modules of this room. Not `common.replay` or
`common.transport`, its siblings.
"""
