"""Judging trained agents: `tandem eval`'s paired trials reported like the paper's Table I
(`trials`), the all-in-one baseline's policy, the discriminator's calibration report, and the
paper's noise and threshold figures drawn from eval summaries (`figures`).

May import: `common.config`, `common.sim`, `common.nets`, `common.agents` and modules of this
room. Not `common.training`.
"""
