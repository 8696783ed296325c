"""Judging trained agents: `tandem eval`'s paired trials reported like the paper's Table I
(`trials`), a trial's record (`records`, below both loops that make records), the options of a
trial on the command line (`options`, shared by `tandem eval` and `tandem robot run`), the
all-in-one baseline's policy and loop (`all_in_one`), the discriminator's calibration report,
and the paper's noise and threshold figures drawn from eval summaries (`figures`).

May import: `common.config`, `common.registry` (`options` names the declared explorers and
discriminators), `common.threads`, `common.sim`, `common.nets`, `common.agents` and modules of
this room. Not `common.training`.
"""
