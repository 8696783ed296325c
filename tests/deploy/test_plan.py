"""`deploy.plan`: config resolution (preset, TOML, --set, flags; the saved config.toml) and the
services' command lines."""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import pytest

from common.config.build import build_config
from common.config.schema import ConfigError
from deploy.launch import add_arguments
from deploy.plan import build_specs, connect_endpoint, default_actor_count, resolve, restart_spec, write_config


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_default_actor_count_leaves_room_for_learners():
    assert default_actor_count(1) == 1
    assert default_actor_count(2) == 1
    assert default_actor_count(4) == 3
    assert default_actor_count(8) == 6
    assert default_actor_count(16) == 13
    assert default_actor_count() >= 1


def test_connect_endpoint():
    assert connect_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert connect_endpoint("tcp/127.0.0.1:9000") == "tcp/127.0.0.1:9000"
    assert connect_endpoint("tcp/10.1.2.3:7447") == "tcp/10.1.2.3:7447"
    assert connect_endpoint("tcp/[::]:7447") == "tcp/[::1]:7447"


def test_resolve_layers_preset_config_overrides_and_flags(tmp_path):
    toml = tmp_path / "mine.toml"
    toml.write_text('[ppo]\nnum_envs = 6\n[actor]\nnum_envs = 3\n')
    args = parse("--preset", "smoke", "--config", str(toml), "--set", "ppo.gamma=0.9", "--envs", "5",
                 "--run", "r1", "--listen", "tcp/0.0.0.0:7999", "--logdir", str(tmp_path / "logs"), "--no-record")
    plan = resolve(args, cpus=2)
    config = plan.config
    assert config.network.explorer_arch == "tiny"  # preset
    assert config.ppo.num_envs == 6  # TOML over preset
    assert config.ppo.gamma == 0.9  # --set over TOML
    assert config.actor.num_envs == 5  # --envs over everything
    assert config.transport.run == "r1" and plan.run == "r1"
    assert config.transport.listen == "tcp/0.0.0.0:7999"
    assert config.transport.router == "tcp/127.0.0.1:7999"
    assert plan.logdir == (tmp_path / "logs").resolve()
    assert Path(config.learner.checkpoint_dir) == plan.logdir / "checkpoints"
    assert plan.actors == 1 and plan.record is False and plan.duration is None
    assert plan.tb_dir == plan.logdir / "tb" and plan.log_dir == plan.logdir / "logs"


def test_resolve_defaults_and_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    plan = resolve(parse("--preset", "cpu2", "--actors", "3"))
    assert plan.run == "default"
    assert plan.logdir == (tmp_path / "runs" / "default").resolve()
    assert plan.actors == 3 and plan.record is True
    assert plan.config.network.discriminator_arch == "small"
    assert resolve(parse("--run", "x")).logdir == (tmp_path / "runs" / "x").resolve()
    with pytest.raises(ConfigError):
        resolve(parse("--set", "ppo.no_such_field=1"))
    with pytest.raises(ConfigError):
        resolve(parse("--envs", "0"))
    with pytest.raises(ConfigError):
        resolve(parse("--duration", "-1"))


def test_saved_config_is_reused_on_restart(tmp_path):
    logdir = tmp_path / "run"
    first = resolve(parse("--preset", "smoke", "--set", "seed=7", "--logdir", str(logdir), "--run", "keep"))
    path = write_config(first)
    assert path == logdir.resolve() / "config.toml"
    with open(path, "rb") as handle:
        assert tomllib.load(handle)["learner"]["checkpoint_dir"] == str(logdir.resolve() / "checkpoints")
    assert build_config(None, path) == first.config  # the file is the whole config
    again = resolve(parse("--logdir", str(logdir)))
    assert again.resumed_config
    assert again.config == first.config and again.run == "keep"
    # an explicit preset starts from the preset instead
    fresh = resolve(parse("--preset", "cpu2", "--logdir", str(logdir)))
    assert not fresh.resumed_config and fresh.config.seed == 0 and fresh.run == "default"


def test_a_saved_config_cut_short_is_refused_not_completed_with_defaults(tmp_path):
    logdir = tmp_path / "run"
    path = write_config(resolve(parse("--preset", "smoke", "--logdir", str(logdir))))
    lines = path.read_text().splitlines(keepends=True)
    cut = "".join(lines[: len(lines) // 2])  # cut at a line end: still valid TOML, half the fields
    path.write_text(cut)
    with pytest.raises(ConfigError, match="config.toml lacks .*: it is damaged"):
        resolve(parse("--logdir", str(logdir)))
    assert path.read_text() == cut  # left as it was
    again = resolve(parse("--preset", "smoke", "--logdir", str(logdir)))  # the way out the error names
    write_config(again)
    assert resolve(parse("--logdir", str(logdir))).config == again.config  # whole again


def test_a_saved_config_from_an_older_tandem_takes_the_defaults_of_fields_added_since(tmp_path):
    import tomli_w

    from common.config.build import FIELDS_ADDED_LATER
    from common.config.schema import TandemConfig

    logdir = tmp_path / "run"
    first = resolve(parse("--preset", "smoke", "--set", "seed=4", "--logdir", str(logdir)))
    path = write_config(first)
    with open(path, "rb") as handle:
        data = tomllib.load(handle)
    for name in FIELDS_ADDED_LATER:  # as an older tandem wrote it
        section, field_name = name.split(".")
        del data[section][field_name]
    path.write_text(tomli_w.dumps(data))
    again = resolve(parse("--logdir", str(logdir)))
    assert again.config == first.config and again.config.seed == 4  # the run's own values, the new at defaults
    assert all(name in again.source for name in FIELDS_ADDED_LATER) and "added to tandem since" in again.source
    # every name in the list is a field of the schema
    defaults = TandemConfig()
    for name in FIELDS_ADDED_LATER:
        section, field_name = name.split(".")
        assert hasattr(getattr(defaults, section), field_name), name


def test_command_lines(tmp_path):
    plan = resolve(parse("--preset", "smoke", "--actors", "3", "--run", "cmd", "--logdir", str(tmp_path),
                         "--listen", "tcp/127.0.0.1:7555"))
    specs = build_specs(plan)
    assert [s.service for s in specs] == ["router", "record", "buffer", "learner-discriminator",
                                          "learner-explorer", "actor", "actor", "actor", "evaluator"]
    config_path = str(plan.config_path)
    for spec in specs:
        assert spec.argv[:4] == [sys.executable, "-m", "common.cli", spec.service]
        assert spec.argv[4:6] == ["--config", config_path]  # every service shares one TOML
    router = specs[0]
    assert router.argv[6:] == ["--listen", "tcp/127.0.0.1:7555", "--run", "cmd", "--id", "router"]
    assert router.ready_text == "tandem router ready"
    assert specs[1].argv[6:] == ["--logdir", str(plan.tb_dir)]
    actors = specs[5:8]
    assert [a.name for a in actors] == ["actor-0", "actor-1", "actor-2"]
    evaluator = specs[8]
    assert evaluator.argv[6:] == ["--id", "0", "--started", repr(plan.started)]  # elapsed_s counts from the launch
    assert evaluator.ready_text == "tandem evaluator 0 ready" and not evaluator.essential
    ids = [a.argv[a.argv.index("--id") + 1] for a in actors]
    assert len(set(ids)) == 3 and all(i.startswith(f"a{n}-") for n, i in enumerate(ids))
    again = restart_spec(plan, actors[0])  # a replacement gets a new id, in the same slot
    assert again.instance_id != actors[0].instance_id and (again.name, again.slot) == ("actor-0", 0)
    assert restart_spec(plan, router) is router
    # every service is restarted; a crash loop of these stops the run
    assert {s.service for s in specs if s.essential} == {"router", "buffer", "learner-discriminator",
                                                         "learner-explorer"}
    no_record = build_specs(resolve(parse("--no-record", "--actors", "0", "--logdir", str(tmp_path),
                                          "--set", "evaluator.enabled=false")))
    assert [s.service for s in no_record] == ["router", "buffer", "learner-discriminator", "learner-explorer"]
