"""Micro-benchmarks behind `tandem bench ...` (env, networks, icp, bayes, buffer, robot) and
`oversize_trace` (where zenoh leaves a trace of an oversized message); each runs as
`python -m common.bench.<name>`. Nothing in `common` but the CLI imports them.

May import: any room of `common` except `common.cli`; not `services` or `deploy`. The benchmarks
of a service live beside it: `services.actor.bench` (`tandem bench actor`) and
`services.buffer.journal_bench` (the buffer's journal); `deploy.oversize` runs a router and a
buffer and watches their memory under oversized messages.
"""
