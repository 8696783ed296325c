"""The config's schema: every field says what it is."""

from __future__ import annotations

from common.config.schema import field_help


def test_every_field_has_help():
    rows = field_help()
    assert rows and all(help_text for _, _, help_text in rows)
