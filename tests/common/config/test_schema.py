"""The config's schema: every field says what it is."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from common.config.schema import field_help


def test_every_field_has_help():
    rows = field_help()
    assert rows and all(help_text for _, _, help_text in rows)


def test_a_clone_of_a_local_checkout_finds_the_reference_assets_beside_its_origin(tmp_path):
    """`git clone /path/to/tandem /tmp/x` (a new user's first step) finds the paper's objects
    where its origin does, with no $TANDEM_REFERENCE; so does a clone of that clone."""
    from common.config.schema import default_reference_dir

    expected = default_reference_dir()
    assert (expected / "objects").is_dir()  # the suite's own checkout has them
    checkout = Path(__file__).resolve().parents[3]
    first, second = tmp_path / "clone", tmp_path / "clone-of-clone"
    subprocess.run(["git", "clone", "--quiet", str(checkout), str(first)], check=True)
    subprocess.run(["git", "clone", "--quiet", str(first), str(second)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("TANDEM_REFERENCE", "PYTHONPATH")}
    for clone in (first, second):
        schema = Path("common") / "config" / "schema.py"
        (clone / schema).write_bytes((checkout / schema).read_bytes())  # the one under test, not the last commit's
        found = subprocess.run([sys.executable, "-c", "from common.config.schema import default_reference_dir as d; "
                                "print(d())"], cwd=clone, env=env, capture_output=True, text=True,
                               check=True).stdout.strip()
        assert Path(found).resolve() == expected.resolve(), clone
