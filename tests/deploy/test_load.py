"""`tandem load` (issue 20, goal 7) at a small scale: real router, real buffer, real clients.

What it must show at any scale: every grid sent is stored, every segment sent reaches the queue,
nothing is counted lost, and both samplers got answers. No rate or latency is asserted."""

from __future__ import annotations

import json

import pytest

from deploy import load


@pytest.mark.timeout(300)
def test_two_synthetic_actors_lose_nothing(tmp_path, capsys):
    out = tmp_path / "load.json"
    assert load.main(["--clients", "2", "--seconds", "2", "--preset", "smoke", "--batches-per-segment", "4",
                      "--json", str(out)]) == 0
    [stage] = json.loads(out.read_text())["stages"]
    sent, buffer = stage["sent"], stage["buffer"]
    assert stage["clients"] == 2 and sent["grids"] > 0 and sent["segments"] > 0
    assert buffer["inserted_total"] == sent["grids"] and stage["accepted_not_stored"] == 0
    assert buffer["grids_received"] == sent["grid_batches"] and buffer["segments_received"] == sent["segments"]
    assert buffer["grid_seq_lost"] == buffer["segment_seq_lost"] == 0
    assert buffer["grid_batches_rejected"] == buffer["segments_rejected"] == 0
    assert stage["sampling"]["grids"]["items"] > 0 and stage["sampling"]["segments"]["requests"] > 0
    assert stage["rss_mib"]["max"]["buffer"] > 0 and stage["rss_mib"]["max"]["router"] > 0
    assert "| 2 |" in capsys.readouterr().out  # the Markdown row
