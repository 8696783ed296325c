"""Judging trained agents: `tandem eval`'s paired trials reported like the paper's Table I
(`trials`), the all-in-one baseline's policy, and the discriminator's calibration report.

May import: `common.config`, `common.sim`, `common.nets`, `common.agents` and modules of this
room. Not `common.training`.
"""
