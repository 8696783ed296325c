"""Everything on the Zenoh wire: key expressions (`keys`); the bytes of a message, its JSON header
and packed arrays (`codec`); the kinds of field a message declares (`fields`) and the one encode
and decode that reads those declarations (`record`); the training messages (`messages`) and the
robot driver protocol's (`driver_wire`); per-sender sequence numbers (`sequence`); each service's
declared metrics fields (`metrics_schema`), sessions (`session`), zenoh's receive limit and the
senders' guard that counts and logs messages above it (`message_limit`), TLS, login and access
control (`security`), publishers and subscribers (`pubsub`), request / reply (`query`), the weights
server and client (`weights_server`, `weights_client`), the learners' client of the buffer's
replay tables (`replay_client`), membership (`membership`), the alternating schedule's phase
protocol (`schedule`), which weight versions to follow (`versions`), and the development TLS
certificates (`certs`).

May import: `common.config`, `common.sim` (the grid encoding), `common.topology` (the roles and
their grants) and modules of this room; not `common.nets`. Imports are absolute, so `zenoh` always means the library.
"""
