"""common/topology.py: one declaration per service, and everything that reads it (issue 19, goal 3:
"adding a service means its module plus one entry")."""

from __future__ import annotations

import importlib
import inspect
import sys

import pytest
import zenoh

from common.topology import OWN, TOPOLOGY, VERBS, WHEN, Grant, Launch, Service, Topology
from common.transport.keys import WEIGHT_KINDS, Keys
from common.transport.metrics_schema import RECORDS
from common.transport.schedule import PHASE_CONTROL
from common.transport.security import VERB_MESSAGES, access_control
from deploy.plan import STARTS, build_specs, resolve
from deploy.supervisor import stop_tiers
from tests.deploy.test_plan import parse


def test_no_two_entries_share_a_name_and_a_double_is_refused():
    names = TOPOLOGY.names()
    assert len(set(names)) == len(names)
    with pytest.raises(ValueError, match="declared twice"):
        Topology((*TOPOLOGY.services, TOPOLOGY.service("buffer")))
    with pytest.raises(ValueError, match="share a start position"):
        Topology((*TOPOLOGY.services, Service("cache", "services.buffer.main", "x",
                                              launch=Launch(start=TOPOLOGY.service("buffer").launch.start,
                                                            stop_share=0.5))))


def test_every_module_has_what_the_cli_calls():
    for service in TOPOLOGY.services:
        module = importlib.import_module(service.module)
        assert callable(module.add_arguments) and callable(module.run), service.name
        assert list(inspect.signature(module.run).parameters) == ["args"], service.name


def test_every_declared_metrics_record_exists_and_every_record_is_declared():
    declared = {s.metrics_record for s in TOPOLOGY.services if s.metrics_record is not None}
    assert declared == set(RECORDS)
    for service in TOPOLOGY.services:
        if service.metrics_record is not None:
            assert RECORDS[service.metrics_record].name == service.name


def test_every_word_of_the_declaration_is_read():
    assert set(VERB_MESSAGES) == set(VERBS)  # access_control turns each verb into zenoh's ACL messages
    assert set(STARTS) == set(WHEN)  # build_specs knows when to start each


def _granted(acl: dict, key: str) -> set[str]:
    """The roles that one of their ingress rules lets do something on `key`."""
    rules = {rule["id"]: rule for rule in acl["rules"] if rule["flows"] == ["ingress"]}
    everyone = next(p["rules"] for p in acl["policies"] if p["id"] == "everyone")
    holders = set()
    for policy in acl["policies"]:
        if policy["id"] == "everyone":
            continue
        for rule_id in [*everyone, *policy["rules"]]:
            rule = rules.get(rule_id)
            if rule and any(zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) for expr in rule["key_exprs"]):
                holders.add(policy["id"])
    return holders


def test_every_key_a_service_uses_is_granted_to_a_role():
    keys = Keys("r")
    publishers = [role for role in TOPOLOGY.roles() if any(s.name == role for s in TOPOLOGY.services)]
    used = {
        "grids": [keys.grids], "segments": [keys.segments],
        "buffer_sample": [keys.buffer_sample], "buffer_segments": [keys.buffer_segments],
        "metrics_all": [keys.metrics_all], "alive_all": [keys.alive_all], "control_all": [keys.control_all],
        "weights_notice": [keys.weights_notice(kind) for kind in WEIGHT_KINDS],
        "weights_serve": [keys.weights_serve(kind) for kind in WEIGHT_KINDS],
        "weights_version": [keys.weights_version(kind) for kind in WEIGHT_KINDS],
        "metrics": [keys.metrics(role, "0") for role in publishers],
        "alive": [keys.alive(role, "0") for role in publishers]
        + [keys.alive(f"weights-{kind}", "zid") for kind in WEIGHT_KINDS],
        "alive_of": [keys.alive_of(role) for role in publishers],
        "control": [keys.control(PHASE_CONTROL)],
    }
    # `tandem robot` logs in as no role, and no role may touch a driver's keys (docs/robot.md)
    robot = {"robot_command": keys.robot_command("d"), "robot_heartbeat": keys.robot_heartbeat("d"),
             "robot_stop": keys.robot_stop("d")}
    # a key added to Keys must be named above, granted or not
    members = {name for name in dir(keys) if not name.startswith("_")} - {"run", "prefix", "parse_alive"}
    assert members == set(used) | set(robot)
    acl = access_control()
    for name, examples in used.items():
        for key in examples:
            assert _granted(acl, key), f"Keys.{name}: no role may use {key}"
    for name, key in robot.items():
        assert not _granted(acl, key), name


def test_every_role_publishes_and_holds_liveliness_under_its_own_name():
    acl = access_control()
    for role in TOPOLOGY.roles():
        policy = next(p for p in acl["policies"] if p["id"] == role)
        assert policy["rules"][:len(OWN)] == [grant.name.format(role=role) for grant in OWN]
    with pytest.raises(ValueError, match="its own name"):
        Service("cache", "services.buffer.main", "x", role="buffer")


def test_a_new_entry_reaches_the_access_rules_and_the_launch_and_nothing_else_is_touched(tmp_path):
    """The goal's claim: a service is its module plus one entry. A copy of the topology with one
    more entry gives the new role its rules and `tandem train` its child, in its place."""
    cache = Service("cache", "services.buffer.main", "a second store of grids", role="cache",
                    grants=(Grant("ingest", "subscribe", ("data/grids",)),
                            Grant("serve", "serve", ("cache/sample",))),
                    launch=Launch(start=7, stop_share=0.5, argv=("--id", "{id}", "--run", "{run}")),
                    metrics_record="buffer")
    topology = Topology((*TOPOLOGY.services, cache))
    before = access_control()

    acl = access_control(topology=topology)
    assert acl["subjects"][0]["usernames"][-1] == "cache"
    assert next(p for p in acl["policies"] if p["id"] == "cache")["rules"] == [
        "own-cache", "alive-cache", "cache-ingest", "cache-serve"]
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert rules["cache-serve"]["key_exprs"] == ["tandem/*/cache/sample"]
    assert rules["cache-serve"]["messages"] == ["declare_queryable", "reply"]
    assert rules["own-cache"]["key_exprs"] == ["tandem/*/metrics/cache/*"]
    assert _granted(acl, "tandem/r/cache/sample") == {"cache"}

    plan = resolve(parse("--preset", "smoke", "--actors", "1", "--run", "new", "--logdir", str(tmp_path)))
    specs = build_specs(plan, topology)
    assert [s.name for s in specs] == [s.name for s in build_specs(plan)] + ["cache"]
    new = specs[-1]
    assert new.argv == [sys.executable, "-m", "common.cli", "cache", "--config", str(plan.config_path),
                        "--id", "0", "--run", "new"]
    assert new.ready_text == "tandem cache 0 ready" and new.instance_id == "0" and not new.essential
    assert (("cache",), 0.5) in stop_tiers(topology)

    assert access_control() == before  # the declaration in use is left as it was
    assert "cache" not in TOPOLOGY.names()
