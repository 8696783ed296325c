"""The help texts of `tandem`'s commands: every preset, the defaults, the registry's names."""

from __future__ import annotations

import pytest

from common.cli import main as cli_main


def _help(*argv: str) -> str:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        cli_main([*argv, "--help"])
    return " ".join(out.getvalue().split())


def test_help_lists_every_preset_and_the_defaults(monkeypatch):
    from common.config.presets import PRESETS

    monkeypatch.setenv("COLUMNS", "1000")  # argparse would wrap 'fixed-not-go-back' at its hyphens

    for command in ("config", "train", "actor", "metrics"):
        text = _help(command)
        assert all(name in text for name in PRESETS), (command, text)
    evaluation = _help("eval")
    assert "(default: 1000)" in evaluation and "(default: edge)" in evaluation and "(default: 0.005)" in evaluation
    assert "(default: None)" not in evaluation and "(default: False)" not in evaluation
    classify = _help("classify")
    assert "--device DEVICE torch device" in classify and "(default: cpu)" in classify


def test_eval_help_lists_the_explorers_and_discriminators_in_their_order(monkeypatch):
    """The choices come from common/registry.py; users see them as they always have."""
    monkeypatch.setenv("COLUMNS", "1000")
    for command in (["eval"], ["sweep", "noise"], ["robot", "run"]):
        text = _help(*command)
        assert ("--explorer EXPLORER random, not-go-back, info-gain, edge, ppo or all-in-one (a policy that also "
                "names the object: no --discriminator)") in text, command
        assert "--explorer-checkpoint EXPLORER_CHECKPOINT explorer.pt for --explorer ppo or all-in-one" in text
        assert "--discriminator DISCRIMINATOR cnn, icp or bayes" in text
        assert "--discriminator-checkpoint DISCRIMINATOR_CHECKPOINT discriminator.pt for --discriminator cnn" in text
    assert "(default: edge)" in _help("eval") and "cnn, icp or bayes (default: icp)" in _help("eval")
