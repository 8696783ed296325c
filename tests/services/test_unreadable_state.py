"""A damaged state file never stops a restarted learner (issue 20, goal 2).

A truncated ``discriminator.pt`` used to stop the learner with "not a readable tandem
checkpoint" at every restart until the launcher gave up, and the same command failed the same
way until someone deleted the file. Here each learner's state files are truncated, as a disk that
lost their tails would leave them: the newest checkpoint, the published-version file and the
schedule file. The real service command then starts, sets each one aside as
``<name>.unreadable-<time>-<pid>``, resumes from the checkpoint before (an error line names both)
and publishes its weights; stopped and started again with the same command, it resumes from the
checkpoint it wrote on the way out, with nothing more set aside.

The buffer's files (snapshot, its metadata, the journal) are covered in tests/services/test_buffer.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config.build import build_config
from common.nets.checkpoint import load_checkpoint, write_json_atomically
from common.sim.objects import load_object_set
from common.training.learners import DiscriminatorLearner, ExplorerLearner
from common.transport.weights_client import WeightsClient
from tests.services.helpers import MetricsWatcher, ServiceProcess
from tests.zenoh_fixtures import run_keys, zenoh_router, zenoh_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(240)

LEARNERS = {
    # kind: (service, learner class, schedule file, options that make the service read that file)
    "discriminator": ("learner-discriminator", DiscriminatorLearner, "discriminator_schedule.json",
                      ["--set", "schedule.mode=alternating"]),
    "explorer": ("learner-explorer", ExplorerLearner, "explorer_schedule.json", []),
}


def _truncate(path: Path) -> bytes:
    """Cut `path` to half its length, as a disk that lost its tail would; returns what is left."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return data[: len(data) // 2]


def _kept(directory: Path, name: str) -> list[Path]:
    return sorted(directory.glob(f"{name}.unreadable-*"))


@pytest.mark.parametrize("kind", sorted(LEARNERS))
def test_truncated_state_files_are_set_aside_and_the_same_command_resumes(kind, zenoh_router, zenoh_session,
                                                                         run_keys, tmp_path):
    service, learner_class, schedule_name, options = LEARNERS[kind]
    config = build_config("smoke")
    objects = load_object_set(config.objects.set, config.objects.resolved_reference_dir())
    learner = learner_class(config, objects, checkpoint_dir=tmp_path, device="cpu")
    for version in (1, 2):  # two checkpoints: the second is the one the disk damages
        learner.version = version
        learner.save()
    write_json_atomically(tmp_path / f"{kind}_published.json", {"version": 2, "time": 0.0})
    write_json_atomically(tmp_path / schedule_name, {"completed_iteration": 0, "iteration_steps": 0, "phase": None})
    damaged = {name: _truncate(tmp_path / name) for name in (f"{kind}.pt", f"{kind}_published.json", schedule_name)}

    def the_command() -> ServiceProcess:
        return ServiceProcess(service, zenoh_router.endpoint, run_keys.run, "--metrics-interval", "0.3",
                              "--set", f"learner.checkpoint_dir={tmp_path}", *options)

    metrics = MetricsWatcher(zenoh_session, run_keys, service)
    weights = WeightsClient(zenoh_session, run_keys, kind, poll_interval=0.2)
    process = the_command()
    try:
        # It resumed the checkpoint before the damaged one and published its weights at once.
        assert weights.wait(1, timeout=60) is not None, process.text()[-3000:]
        fields = metrics.wait_for(lambda f: f.get("resumed") and len(f.get("files_kept_aside") or []) == 3, timeout=30)
        assert fields["version"] >= 1
        process.stop()
        text = process.text()
        for name, left in damaged.items():
            kept = _kept(tmp_path, name)
            assert len(kept) == 1 and kept[0].read_bytes() == left, name  # kept as it was, under a new name
            assert str(kept[0]) in fields["files_kept_aside"]
            assert kept[0].name in text  # named in the log
        older = tmp_path / f"{kind}.1.pt"
        line = next(line for line in text.splitlines() if "resumed from the older" in line)
        assert str(older) in line and str(tmp_path / f"{kind}.pt") in line, line
        assert "Traceback" not in text
        _, saved, _ = load_checkpoint(tmp_path / f"{kind}.pt")  # written on the way out
        assert saved.version >= 1

        # The same command again: it resumes what it wrote, and nothing more is set aside.
        process = the_command()
        fields = metrics.wait_for(lambda f: f.get("resumed") and f.get("files_kept_aside") == [] and f.get("pid")
                                  == process.process.pid, timeout=60)
        assert fields["version"] >= saved.version
        process.stop()
        assert "unreadable" not in process.text()
        assert all(len(_kept(tmp_path, name)) == 1 for name in damaged)
    finally:
        process.kill_quietly()
        weights.close()
        metrics.close()
