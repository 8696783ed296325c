"""`tandem robot`: a trained pair on a finger through a robot driver protocol over Zenoh.

`runner` plays `tandem eval`'s episodes against a driver (`client` speaks the protocol of
`common.transport.driver_wire`, `episode` keeps the grid from the driver's readings, `records`
writes what eval writes); `driver` serves any `Driver` over Zenoh and `sim_driver` is the
PyBullet finger behind it (`tandem robot serve-sim`).

May import: `common.config`, `common.files`, `common.sim`, `common.agents`, `common.evaluation`,
`common.transport` and modules of this room. Not `common.training`.
"""
