"""`tandem config`: floats printed short, kept exact in files."""

from __future__ import annotations

from common.cli import main as cli_main


def test_config_prints_floats_short_and_keeps_them_exact(capsys):
    from common.config.build import to_toml
    from common.config.schema import TandemConfig

    height = TandemConfig().world.finger_height
    assert repr(height) == "0.10462500000000001"  # 0.05 + 0.05 + 0.0185 * 0.25: what is stored, unchanged
    assert cli_main(["config"]) == 0
    out = capsys.readouterr().out
    assert "finger_height = 0.104625\n" in out and "0.10462500000000001" not in out
    assert "finger_height = 0.10462500000000001" in to_toml(TandemConfig())  # files keep every bit
    assert cli_main(["config", "--fields"]) == 0
    assert "world.finger_height = 0.104625\n" in capsys.readouterr().out
