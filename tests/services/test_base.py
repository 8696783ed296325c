"""What every service shares: flags that are config fields, one to one; the heartbeat while a
loop waits; and what the two learners share (`LearnerService`)."""

from __future__ import annotations

import argparse
import threading
import time

from common.config.build import build_config
from services.base import Service, add_common_arguments, add_config_flags, config_from_args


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


class _Counting(Service):
    """A service without a session: its heartbeat is counted instead of published."""

    metrics_interval = 0.05

    def __init__(self, config):
        super().__init__(config, "counting")
        self.beats = 0

    def publish_metrics(self) -> None:
        self.beats += 1


def test_pause_keeps_the_heartbeat_and_ends_on_a_stop_request():
    service = _Counting(build_config("smoke"))
    started = time.monotonic()
    assert service.pause(0.3) is True and time.monotonic() - started >= 0.3
    assert 3 <= service.beats <= 8  # one at once, then about every 0.05 s (waits are 0.1 s slices)
    service.beat()
    before = service.beats
    service.beat()  # not due yet
    assert service.beats == before
    threading.Timer(0.2, service.request_stop).start()
    started = time.monotonic()
    assert service.pause(30) is False and time.monotonic() - started < 5 and service.stopped


class _FakeWeightsServer:
    def __init__(self):
        self.published: list[tuple[int, bytes]] = []

    def publish(self, data, version, **notice):
        self.published.append((version, data))

    def latest(self):
        return self.published[-1] if self.published else None


def test_learner_service_publishes_past_a_crashed_run_and_undoes_nonfinite_weights(tmp_path):
    """The shared learner parts, without a session: versions published after the last checkpoint
    are never issued again; non-finite weights go back to the last published ones, unpublished;
    a checkpoint is written only once there is something to keep."""
    import torch

    from common.nets.checkpoint import load_checkpoint, write_json_atomically
    from services.learner_discriminator.main import DiscriminatorLearnerService

    checkpoints = tmp_path / "checkpoints"
    config = build_config("smoke", overrides=[f"learner.checkpoint_dir={checkpoints}"])
    fresh = DiscriminatorLearnerService(config, "d0")
    assert fresh.learner.version == 0 and not fresh.resumed
    fresh.checkpoint()  # nothing learned, nothing published: nothing written
    assert not (checkpoints / "discriminator.pt").exists() and fresh.checkpoints == 0

    write_json_atomically(checkpoints / "discriminator_published.json", {"version": 5})
    service = DiscriminatorLearnerService(config, "d0")
    assert service.learner.version == 6 and service.resumed_version == 6 and service.checkpoint_version == 0
    service.weights = _FakeWeightsServer()
    assert service.publish() == 6 and service.published_version == 6
    good = service.weights.published[-1][1]
    with torch.no_grad():
        next(service.learner.module.parameters()).fill_(float("nan"))
    service.trained_since_publish = True
    assert service.publish(bump=True) == 6  # undone: the good weights are out already
    assert len(service.weights.published) == 1 and service.nonfinite_undone == 1
    assert service.learner.nonfinite() == [] and not service.trained_since_publish
    assert service.publish(bump=True) == 7 and service.weights.published[-1][1] == good
    service.checkpoint()
    assert load_checkpoint(checkpoints / "discriminator.pt")[1].version == 7 and service.checkpoints == 1
