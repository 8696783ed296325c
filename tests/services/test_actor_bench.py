"""The actor benchmark runs and reports its figures (speed itself is measured, not asserted)."""

from __future__ import annotations

from services.actor import bench


def test_actor_bench_reports_each_pair_and_the_scaling_table():
    lines: list[str] = []
    figures = bench.run(out=lines.append, seconds=0.05, num_envs=2, pairs=[bench.CHEAP_PAIR],
                        scaling_envs=(2,))
    assert figures["bare_env_steps_per_s"] > 0 and figures["window+sparse_steps_per_s"] > 0
    scaling = figures["cheap_pair_2_envs"]
    assert scaling["bare"] > 0 and scaling["no_weights"] > 0 and scaling["cheap"] > 0
    assert any("'window' explorer + 'sparse' discriminator" in line for line in lines)
    assert any(line.startswith("| 2 |") for line in lines)


def test_segment_length_keeps_segments_bounded():
    assert bench.segment_length_for(16) == 128
    assert bench.segment_length_for(128) == 32
    assert bench.segment_length_for(1024) == 16
