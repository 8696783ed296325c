"""What every service shares: flags that are config fields, one to one."""

from __future__ import annotations

import argparse

from services.base import add_common_arguments, add_config_flags, config_from_args


def parser_with(*fields):
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    add_config_flags(parser, *fields)
    return parser


def test_a_config_flag_sets_its_field_and_says_so_in_its_help():
    parser = parser_with("learner.metrics_interval", ("--metrics-every", "buffer.metrics_interval"))
    text = " ".join(parser.format_help().split())  # argparse wraps lines
    assert "--metrics-interval" in text and "sets learner.metrics_interval; default 2.0" in text
    assert "--metrics-every" in text and "sets buffer.metrics_interval" in text
    config = config_from_args(parser.parse_args(["--metrics-interval", "0.25", "--metrics-every", "4"]))
    assert config.learner.metrics_interval == 0.25 and config.buffer.metrics_interval == 4.0


def test_without_the_flag_the_config_decides_and_the_flag_wins_over_set():
    parser = parser_with("learner.metrics_interval")
    assert config_from_args(parser.parse_args(["--set", "learner.metrics_interval=7"])).learner.metrics_interval == 7.0
    both = parser.parse_args(["--set", "learner.metrics_interval=7", "--metrics-interval", "3"])
    assert config_from_args(both).learner.metrics_interval == 3.0
    assert config_from_args(parser.parse_args([])).learner.metrics_interval == 2.0
