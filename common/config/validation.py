"""`validate`: one pass over the whole config, before any service starts.

It checks every value's range, the architecture and object-set names, the schedule mode, the
endpoints, the combinations a mode cannot run, and that the messages a config implies fit its
message limit, and names every bad value at once.
"""

from __future__ import annotations

import math
from typing import Any

from common.config.modes import (MAX_ALL_IN_ONE_OBJECTS, actor_explorers, all_in_one, episode_discriminators,
                                 trains_discriminator, trains_explorer)
from common.config.schema import (BAYES_READINGS, DISCRIMINATOR_STARTS, REWARDS, SENSOR_MODELS, ConfigError, TandemConfig,
                                  field_help)
from common.registry import architectures_of, fixed_explorers, spoken_list, teachers, template_architectures

GRID_WIRE_BYTES = 60 * 60 + 2  # one grid and its int16 label on the wire, uncompressed
MESSAGE_BYTES_RANGE = (1 << 20, 256 << 20)  # at least a batch; at most the zenoh receive limit
_ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_KEY_FORBIDDEN = set("/*$?#@ \t\r\n")


def _check_endpoint(value: Any) -> str | None:
    if not isinstance(value, str) or "/" not in value:
        return "must look like PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"
    protocol, address = value.split("/", 1)
    if protocol not in _ENDPOINT_PROTOCOLS:
        return f"unknown protocol {protocol!r}; known: {', '.join(_ENDPOINT_PROTOCOLS)}"
    if not address.strip():
        return "has no address after the protocol"
    return None


def _check_object_set(spec: Any) -> str | None:
    if spec == "reference":
        return None
    parts = spec.split(":") if isinstance(spec, str) else []
    if len(parts) != 3 or parts[0] != "generated":
        return "must be 'reference' or 'generated:SEED:N'"
    if not parts[1].isdigit():
        return "SEED in 'generated:SEED:N' must be a non-negative integer"
    if not parts[2].isdigit() or int(parts[2]) < 2:
        return "N in 'generated:SEED:N' must be an integer of at least 2"
    return None


def _check_device(spec: Any) -> str | None:
    if not isinstance(spec, str):
        return "must be a string"
    spec = spec.strip().lower()
    if spec in ("auto", "cpu", "cuda") or (spec.startswith("cuda:") and spec[5:].isdigit()):
        return None
    return "must be 'auto', 'cpu', 'cuda' or 'cuda:N'"


def _object_count(spec: str) -> int:
    """Objects in a valid object-set spec, without loading it: the reference set has 10."""
    return 10 if spec == "reference" else int(spec.split(":")[2])


def validate(config: TandemConfig) -> TandemConfig:
    """Check every value's range, the architecture and object-set names, the schedule mode, the
    endpoints and that the messages a config implies fit its message limit. Raises one
    `ConfigError` with a line per bad value ("section.field = value: what is wrong")."""
    problems: list[str] = []

    def bad(name: str, value: Any, why: str) -> None:
        problems.append(f"{name} = {value!r}: {why}")

    def value_of(name: str) -> Any:
        obj: Any = config
        for part in name.split("."):
            obj = getattr(obj, part)
        return obj

    def number(name: str, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
               hi_open: bool = False) -> None:
        value = value_of(name)
        if isinstance(value, float) and not math.isfinite(value):
            return None  # reported once, by the finiteness check below
        if lo is not None and (value <= lo if lo_open else value < lo):
            return bad(name, value, f"must be {'above' if lo_open else 'at least'} {lo}"
                       + (f" and {'below' if hi_open else 'at most'} {hi}" if hi is not None else ""))
        if hi is not None and (value >= hi if hi_open else value > hi):
            return bad(name, value, f"must be {'below' if hi_open else 'at most'} {hi}"
                       + (f" and {'above' if lo_open else 'at least'} {lo}" if lo is not None else ""))

    # every float must be finite, whatever its range
    for dotted, _, _ in field_help():
        value = value_of(dotted)
        items = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in items):
            bad(dotted, value, "must be finite")

    number("seed", 0)
    number("world.workspace", 0, lo_open=True)
    number("world.step", 0, lo_open=True)
    number("world.finger_height", 0, lo_open=True)
    number("world.object_height", 0, lo_open=True)
    number("world.translate_range", 0)
    number("world.sensor_noise", 0, 1)
    number("world.max_actions", 1)
    if config.world.sensor not in SENSOR_MODELS:
        bad("world.sensor", config.world.sensor, f"must be one of {', '.join(map(repr, SENSOR_MODELS))}")
    lo, hi = config.world.yaw_range_deg
    if lo > hi:
        bad("world.yaw_range_deg", config.world.yaw_range_deg, "the first angle must not exceed the second")
    if config.world.step >= config.world.workspace > 0:
        bad("world.step", config.world.step, "must be smaller than world.workspace")
    why = _check_object_set(config.objects.set)
    if why:
        bad("objects.set", config.objects.set, why)
    for kind in ("explorer", "discriminator"):
        name, known = f"network.{kind}_arch", architectures_of(kind)
        if value_of(name) not in known:
            bad(name, value_of(name), f"unknown {kind} architecture; known: {', '.join(known)}")
    why = _check_device(config.network.device)
    if why:
        bad("network.device", config.network.device, why)
    number("episode.confidence_threshold", 0, 1, lo_open=True)
    for name in ("ppo.num_envs", "ppo.steps_per_env", "ppo.num_minibatches", "ppo.update_epochs", "ppo.total_steps"):
        number(name, 1)
    if config.ppo.num_minibatches > config.ppo.num_envs * config.ppo.steps_per_env >= 1:
        bad("ppo.num_minibatches", config.ppo.num_minibatches,
            f"more minibatches than the {config.ppo.num_envs * config.ppo.steps_per_env} samples of a batch")
    number("ppo.gamma", 0, 1)
    number("ppo.gae_lambda", 0, 1)
    for name in ("ppo.clip_coef", "ppo.max_grad_norm", "ppo.learning_rate"):
        number(name, 0, lo_open=True)
    for name in ("ppo.ent_coef", "ppo.vf_coef"):
        number(name, 0)
    number("discriminator.learning_rate", 0, lo_open=True)
    number("discriminator.batch_size", 1, 1 << 16)
    number("discriminator.epochs_per_iteration", 1)
    number("discriminator.test_fraction", 0, 1, hi_open=True)
    if config.bayes.readings not in BAYES_READINGS:
        bad("bayes.readings", config.bayes.readings, f"must be one of {list(BAYES_READINGS)}")
    if config.discriminator.start not in DISCRIMINATOR_STARTS:
        bad("discriminator.start", config.discriminator.start, f"must be one of {list(DISCRIMINATOR_STARTS)}")
    elif (config.discriminator.start == "geometry"
          and config.network.discriminator_arch not in template_architectures()):
        bad("discriminator.start", config.discriminator.start,
            f"only the {spoken_list(template_architectures())} discriminators have object templates to "
            f"start from geometry, "
            f"not network.discriminator_arch = {config.network.discriminator_arch!r}")
    number("buffer.capacity", 1)
    number("buffer.min_size_to_sample", 0)
    if config.buffer.min_size_to_sample > config.buffer.capacity >= 1:
        bad("buffer.min_size_to_sample", config.buffer.min_size_to_sample,
            f"exceeds buffer.capacity ({config.buffer.capacity}): sampling would never start")
    number("buffer.samples_per_insert", 0, lo_open=True)
    number("buffer.samples_per_insert_tolerance", 0)
    number("buffer.max_policy_lag", 0)
    number("buffer.segment_queue", 1)
    number("buffer.save_interval", 0)
    number("buffer.metrics_interval", 0, lo_open=True)
    for name in ("actor.num_envs", "actor.publish_grids_every", "actor.segment_length"):
        number(name, 1)
    for name in ("actor.metrics_interval", "actor.weights_poll"):
        number(name, 0, lo_open=True)
    for name in ("transport.router", "transport.listen"):
        why = _check_endpoint(value_of(name))
        if why:
            bad(name, value_of(name), why)
    run = config.transport.run
    if not isinstance(run, str) or not run or len(run) > 128 or set(run) & _KEY_FORBIDDEN:
        bad("transport.run", run, "must be 1-128 characters with none of / * $ ? # @ or whitespace")
    lo_bytes, hi_bytes = MESSAGE_BYTES_RANGE
    limit = config.transport.max_message_bytes
    number("transport.max_message_bytes", lo_bytes, hi_bytes)
    if lo_bytes <= limit <= hi_bytes:
        # What the config makes services send must fit the limit it gives them.
        sizes = {
            "actor.segment_length x actor.num_envs (one PPO segment)":
                config.actor.segment_length * config.actor.num_envs * (GRID_WIRE_BYTES + 14),
            "actor.publish_grids_every (one grid batch)": config.actor.publish_grids_every * (GRID_WIRE_BYTES + 13),
            "discriminator.batch_size (one sample reply)": config.discriminator.batch_size * GRID_WIRE_BYTES + 4096,
        }
        for what, size in sizes.items():
            if size > limit:
                bad("transport.max_message_bytes", limit, f"{what} needs {size} bytes")
    if config.ppo.reward not in REWARDS:
        bad("ppo.reward", config.ppo.reward, f"must be one of {', '.join(map(repr, REWARDS))}")
    if config.ppo.teacher and config.ppo.teacher not in teachers():
        bad("ppo.teacher", config.ppo.teacher, f"must be '' or one of {', '.join(map(repr, teachers()))}")
    elif config.ppo.teacher and all_in_one(config):
        bad("ppo.teacher", config.ppo.teacher, "a fixed explorer only moves; an all-in-one explorer also predicts")
    number("ppo.true_class_gain", 0, 10)
    if config.ppo.true_class_gain and all_in_one(config):
        bad("ppo.true_class_gain", config.ppo.true_class_gain,
            "an all-in-one explorer has no discriminator whose probabilities could pay it")
    number("ppo.teacher_coef", 0)
    number("ppo.teacher_updates", 0)
    if config.schedule.mode not in ("async", "alternating"):
        bad("schedule.mode", config.schedule.mode, "must be 'async' or 'alternating'")
    if config.actor.explorer not in actor_explorers():
        bad("actor.explorer", config.actor.explorer, f"must be one of {', '.join(map(repr, actor_explorers()))}")
    number("actor.guest_envs", 0)
    if config.actor.guest_envs and not config.actor.guest_explorers:
        bad("actor.guest_explorers", config.actor.guest_explorers, "guest envs need at least one fixed explorer")
    for name in config.actor.guest_explorers:
        if name not in fixed_explorers():
            bad("actor.guest_explorers", config.actor.guest_explorers,
                f"{name!r} is not a fixed explorer; known: {', '.join(map(repr, fixed_explorers()))}")
    if config.actor.guest_envs and not trains_discriminator(config):
        bad("actor.guest_envs", config.actor.guest_envs, "guest envs only make grids for the discriminator "
            "learner, and this configuration trains none")
    if config.episode.discriminator not in episode_discriminators():
        bad("episode.discriminator", config.episode.discriminator,
            f"must be one of {', '.join(map(repr, episode_discriminators()))}")
    elif config.actor.explorer in fixed_explorers() and not trains_discriminator(config):
        bad("episode.discriminator", config.episode.discriminator,
            f"with the fixed explorer {config.actor.explorer!r} nothing would train; a fixed explorer trains the "
            "'learned' discriminator (to measure it with ICP, use tandem eval)")
    elif all_in_one(config) and _check_object_set(config.objects.set) is None \
            and _object_count(config.objects.set) > MAX_ALL_IN_ONE_OBJECTS:
        bad("episode.discriminator", config.episode.discriminator,
            f"an all-in-one explorer predicts at most {MAX_ALL_IN_ONE_OBJECTS} objects; {config.objects.set!r} has more")
    if config.schedule.mode == "alternating" and not (trains_explorer(config) and trains_discriminator(config)):
        bad("schedule.mode", config.schedule.mode, "alternating hands over between the two learners; with "
            f"actor.explorer = {config.actor.explorer!r} and episode.discriminator = "
            f"{config.episode.discriminator!r} only one trains: use 'async'")
    number("schedule.explorer_steps_per_iteration", 1)
    number("schedule.initial_random_grids", 0)
    if not str(config.learner.checkpoint_dir).strip():
        bad("learner.checkpoint_dir", config.learner.checkpoint_dir, "must name a directory")
    number("learner.checkpoint_interval", 0, lo_open=True)
    number("learner.publish_interval", 0, lo_open=True)
    for name in ("learner.metrics_interval", "learner.request_timeout", "learner.holdout_interval",
                 "transport.router_metrics_interval"):
        number(name, 0, lo_open=True)
    number("learner.holdout_samples", 1)
    number("learner.fetch_grids", 1)
    number("eval.trials", 1)
    number("eval.seed", 0)
    number("eval.workers", 0)
    number("eval.envs_per_worker", 1)
    why = _check_device(config.eval.device)
    if why:
        bad("eval.device", config.eval.device, why)
    number("eval.sample_pictures", 0)
    noises = config.eval.sweep_noises
    if not noises or any(not 0.0 <= noise <= 1.0 for noise in noises) or len(set(noises)) != len(noises):
        bad("eval.sweep_noises", noises, "must be distinct flip probabilities in [0, 1], at least one")
    number("evaluator.interval", 0)
    number("evaluator.give_up_after", 0)
    number("evaluator.trials", 1)
    number("evaluator.seed", 0)
    number("evaluator.envs", 1)
    number("evaluator.nice", 0, 19)
    number("evaluator.metrics_interval", 0, lo_open=True)
    if problems:
        raise ConfigError("invalid config:\n  " + "\n  ".join(problems) if len(problems) > 1
                          else f"invalid config: {problems[0]}")
    return config
