"""Replay as tables, after DeepMind Reverb, independent of Zenoh: a table is a sampler, a remover
and a rate limiter, with its files as one further concern, and its clients insert and sample
without seeing its insides.

* `grid_table.GridTable`: the discriminator's grids: the compact grid store (`grid_store`, its
  entries and checks), the sample-to-insert rate limiter (`rate_limiter`), and its files: a
  snapshot (`grid_snapshot`) and the append-only journal replayed after a crash (`journal`),
  together in `grid_files`.
* `segment_table.SegmentTable`: the explorer's PPO segments: a bounded queue under the
  policy-lag rule (`segment_queue`).

The buffer service and the in-process trainer both use the tables. They take and give the wire's
records (`GridBatch` and `Segment` in, `SampleReply` and `SegmentReply` out), so that a batch is
one record from the actor to the learner.

May import: `common.config`, `common.files`, `common.sim` (the grid encoding),
`common.transport.messages` (message types only) and modules of this room. Not `common.nets`.
"""
