"""Co-training: PPO for the explorer, supervised training for the discriminator, the two
learners' state and checkpoints, the actor's algorithm over K envs (`actor_core`), and the
single-process runner that wires them without Zenoh (`inprocess`).

May import: `common.config`, `common.files`, `common.sim`, `common.nets`, `common.replay`,
`common.transport` (message types only), `common.agents` and modules of this room. Not
`common.evaluation`.
"""
