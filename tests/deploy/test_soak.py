"""`tandem soak`: its bounds, how it names processes, and its figure and summary from samples."""

from __future__ import annotations

import argparse
import sys

from deploy import soak


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    soak.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_minutes_are_bounded(tmp_path):
    assert soak.run(_args("--minutes", "31", "--out", str(tmp_path))) == 2
    assert soak.run(_args("--minutes", "0", "--out", str(tmp_path))) == 2
    assert not (tmp_path / "launcher.out").exists()  # nothing was started


def test_labels():
    python = sys.executable
    assert soak.label([python, "-m", "common.cli", "buffer", "--config", "c.toml", "--id", "0"]) == "buffer"
    assert soak.label([python, "-m", "common.cli", "actor", "--config", "c.toml", "--id", "a1-3f2e"]) == "actor a1"
    assert soak.label([python, "-c", "pass"]) is None


def test_plot_and_summary(tmp_path):
    seq = {"grids": {"received": 10, "gaps": 1, "lost": 3, "late": 0, "duplicates": 0, "restarts": 0},
           "segments": {"received": 4, "gaps": 0, "lost": 0, "late": 0, "duplicates": 0, "restarts": 1}}
    samples = [{"minutes": m * 0.5, "rss_mb": {"router": 50.0 + m, "buffer": None if m == 1 else 30.0},
                "buffer": {"pid": 7 if m < 2 else 8, "size": 100 * m, "inserted_total": 100 * m, "seq": seq}, "versions": {"explorer": m},
                "restarts": int(m >= 1), "killed": ["buffer"] if m == 1 else []} for m in range(3)]
    result = {"argv": "tandem train ...", "minutes": 1.5, "interval": 30.0, "exit_status": 0, "samples": samples}
    soak.plot(samples, tmp_path / "soak.png", "t")
    assert (tmp_path / "soak.png").stat().st_size > 1000
    text = soak.summary_markdown(result)
    assert "| router | 50 | 52 | 52 | - |" in text  # not every service was restarted yet
    assert "summed over 2 buffer process(es)" in text and "| lost | 6 | 0 |" in text and "launcher restarts 1" in text and "['buffer']" in text


def test_summary_checks_rss_after_every_service_restarted_once():
    """Issue 20: after the first restart of each service (the router too) every process's RSS must
    stay within 10%; the summary says per process whether it did."""
    assert soak.KILL_ORDER[-1] == "router"
    samples = []
    for m, victim in enumerate([*soak.KILL_ORDER, None, None]):
        router = 300.0 + 67 * min(m, 4) + (40 if m == 7 else 0)  # steps until the round ends, then +40
        samples.append({"minutes": m, "rss_mb": {"router": router, "buffer": 200.0},
                        "buffer": {"pid": 1, "size": 1, "inserted_total": 1, "seq": {}}, "versions": {},
                        "restarts": m, "killed": [victim] if victim else []})
    text = soak.summary_markdown({"argv": "x", "minutes": 8, "interval": 60, "exit_status": 0, "samples": samples})
    assert "| buffer | 200 | 200 | 200 | 200 / 200 (+0%, flat within 10%) |" in text
    assert "| router | 300 | 608 | 608 | 568 / 608 (+7%, flat within 10%) |" in text
    samples[-1]["rss_mb"]["router"] = 700.0
    text = soak.summary_markdown({"argv": "x", "minutes": 8, "interval": 60, "exit_status": 0, "samples": samples})
    assert "568 / 700 (+23%, NOT flat within 10%)" in text
