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
    assert "| router | 50 | 52 | 52 |" in text
    assert "summed over 2 buffer process(es)" in text and "| lost | 6 | 0 |" in text and "launcher restarts 1" in text and "['buffer']" in text
