"""Micro-benchmarks behind `tandem bench ...` (env, networks, buffer, journal, oversized
messages); each runs as `python -m common.bench.<name>`. Nothing in `common` imports them.

May import: any room of `common` except `common.cli` (though `oversize` starts it as a process).
"""
