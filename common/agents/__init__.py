"""The agents that act on grids: explorers (learned PPO and the fixed baselines) and
discriminators (CNN, ICP against the object meshes, the exact Bayes posterior).

May import: `common.config`, `common.sim`, `common.nets` and modules of this room.
"""
