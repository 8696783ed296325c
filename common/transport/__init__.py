"""Everything on the Zenoh wire: key expressions and message schemas (`wire`), each service's
declared metrics fields (`metrics_schema`), sessions, publishers, subscribers, weights server
and client, membership (`zenoh_io`), the alternating schedule's phase protocol (`schedule`),
which weight versions to follow (`versions`), and the development TLS certificates (`certs`).

May import: `common.config`, `common.sim` (the grid encoding) and modules of this room; not
`common.nets`. Imports are absolute, so `zenoh` always means the library.
"""
