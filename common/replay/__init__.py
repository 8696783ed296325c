"""The buffer's data structures, independent of Zenoh: the compact grid store and its
snapshots, the explorer's segment queue, the sample-to-insert rate limiter, and the append-only
journal replayed after a crash. The store takes and gives the wire's records (`GridBatch` in,
`SampleReply` out), so that a batch is one record from the actor to the learner.

May import: `common.config`, `common.files`, `common.sim` (the grid encoding),
`common.transport.messages` (message types only) and modules of this room. Not `common.nets`.
"""
