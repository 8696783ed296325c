"""The agents that act on grids: explorers (learned PPO and the fixed baselines) and
discriminators (CNN, ICP against the object meshes, the exact Bayes posterior), and the part
of the episode loop that the actor and the evaluation share (`judging`: judge each env's grid only
when its view changed, end on confidence above the threshold or truncation).

May import: `common.config`, `common.registry` (whose names its classes register against),
`common.sim`, `common.nets` and modules of this room.
"""
