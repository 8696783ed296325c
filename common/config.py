"""Every parameter of tandem, typed, with its default and its help, in one place.

A deployment is described by one `TandemConfig`. It is built from a preset, then a TOML file,
then command-line overrides of the form ``section.field=value``, each layer replacing what the one
before set. Defaults are the paper's or its authors' reference values unless a comment says why
not. Help strings live in `field(metadata={"help": ...})` so that `tandem config --help-fields`
and the docs read from the same source.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import tomli_w


def _f(default: Any, help: str, **kwargs: Any) -> Any:
    if isinstance(default, (list, dict)):  # mutable defaults need a factory
        return field(default_factory=lambda: type(default)(default), metadata={"help": help}, **kwargs)
    return field(default=default, metadata={"help": help}, **kwargs)


def default_cache_dir() -> Path:
    """Where built meshes and URDFs go: $TANDEM_CACHE, else ~/.cache/tandem. Never ../shared."""
    return Path(os.environ.get("TANDEM_CACHE", Path.home() / ".cache" / "tandem"))


def default_reference_dir() -> Path:
    """The paper's objects and finger: $TANDEM_REFERENCE, else ../shared/reference beside the checkout."""
    env = os.environ.get("TANDEM_REFERENCE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent.parent / "shared" / "reference"


@dataclass
class WorldConfig:
    """The floating-finger world; every default is the authors' reference value."""

    workspace: float = _f(0.30, "side of the square workspace, metres")
    step: float = _f(0.005, "length of one move and side of one grid cell, metres")
    finger_height: float = _f(
        0.05 + 0.05 + 0.0185 * 0.25,
        "height of the upside-down finger's base frame; its rounded tip dips below the 5 cm top",
    )
    object_height: float = _f(0.05, "extrusion height of every polygon, metres")
    object_center: tuple[float, float] = _f((0.15, 0.15), "nominal object position (x, y), metres")
    translate_range: float = _f(0.01, "object shift is uniform in +-translate_range/2 in x and y, metres")
    yaw_range_deg: tuple[float, float] = _f((0.0, 360.0), "object yaw is uniform in this range, degrees")
    sensor_noise: float = _f(0.005, "probability that a contact reading is flipped (paper trains at 0.5%)")
    max_actions: int = _f(2000, "actions after which an episode is truncated")
    start_on_border: bool = _f(True, "walk the diagonal from (0, 0) until first contact before the policy acts")


@dataclass
class ObjectsConfig:
    set: str = _f("reference", "object set: 'reference' or 'generated:SEED:N'")
    cache_dir: str = _f("", "built meshes and URDFs; empty means $TANDEM_CACHE or ~/.cache/tandem")
    reference_dir: str = _f("", "the paper's assets; empty means ../shared/reference beside the checkout")

    def resolved_cache_dir(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir else default_cache_dir()

    def resolved_reference_dir(self) -> Path:
        return Path(self.reference_dir) if self.reference_dir else default_reference_dir()


@dataclass
class NetworkConfig:
    discriminator_arch: str = _f("paper", "discriminator architecture: 'paper' (130 MFLOP) or a cheaper one")
    explorer_arch: str = _f("paper", "explorer architecture: 'paper' or a cheaper one")
    device: str = _f("auto", "'auto' (CUDA when present), 'cpu' or 'cuda'")


@dataclass
class EpisodeConfig:
    confidence_threshold: float = _f(0.98, "the discriminator ends an episode above this confidence")


@dataclass
class PPOConfig:
    """The explorer learner; defaults are the authors' hyperparameters."""

    num_envs: int = _f(16, "environments whose rollouts make one update (the authors' 16)")
    steps_per_env: int = _f(128, "steps per environment per update")
    num_minibatches: int = _f(4, "minibatches per epoch")
    update_epochs: int = _f(4, "passes over each batch")
    gamma: float = _f(0.99, "discount")
    gae_lambda: float = _f(0.95, "GAE lambda")
    clip_coef: float = _f(0.1, "PPO ratio clip")
    clip_vloss: bool = _f(True, "clip the value loss like the policy ratio")
    ent_coef: float = _f(0.05, "entropy bonus")
    vf_coef: float = _f(0.5, "value loss coefficient")
    max_grad_norm: float = _f(0.5, "gradient clipping norm")
    learning_rate: float = _f(1e-3, "Adam learning rate")
    anneal_lr: bool = _f(True, "anneal the learning rate linearly to 0 over total_steps")
    total_steps: int = _f(50_000_000, "env steps over which lr anneals (the authors trained 47.6M)")
    norm_adv: bool = _f(True, "normalise advantages per minibatch")


@dataclass
class DiscriminatorTrainConfig:
    learning_rate: float = _f(1e-3, "Adam learning rate (a fresh Adam each alternating iteration)")
    batch_size: int = _f(64, "samples per gradient step")
    epochs_per_iteration: int = _f(15, "N_d: epochs per alternating iteration (paper: 15)")
    test_fraction: float = _f(0.2, "share of the buffer's episodes whose grids are held out for accuracy "
                                   "(authors: 80/20 split); they are evicted with the rest, oldest first")


@dataclass
class BufferConfig:
    capacity: int = _f(1_000_000, "labelled grids kept; the oldest are evicted first (paper: 1e6)")
    min_size_to_sample: int = _f(1_000, "grids stored before the discriminator learner may sample")
    samples_per_insert: float = _f(8.0, "target discriminator samples per inserted grid (Reverb-style)")
    samples_per_insert_tolerance: float = _f(
        2_000.0, "how far, in samples, the sample/insert balance may drift before one side waits"
    )
    max_policy_lag: int = _f(2, "drop PPO segments whose explorer version lags the current by more")
    segment_queue: int = _f(64, "PPO segments held for the explorer learner")
    save_interval: float = _f(600.0, "seconds between snapshots of the stored grids to learner.checkpoint_dir "
                                     "(written beside the service, which keeps running); 0: only at exit")


@dataclass
class ActorConfig:
    num_envs: int = _f(8, "environments stepped in one actor process, inference batched over them")
    publish_grids_every: int = _f(256, "grids per published batch")
    segment_length: int = _f(128, "steps per env in one published PPO segment")
    metrics_interval: float = _f(2.0, "seconds between metrics messages")
    weights_poll: float = _f(0.5, "seconds between checks for newer weights (notices also wake it)")
    incremental_inference: bool = _f(True, "evaluate 'window' explorers and 'sparse' discriminators with "
                                           "common.incremental (same outputs, far cheaper); false: torch")


@dataclass
class TransportConfig:
    router: str = _f("tcp/127.0.0.1:7447", "endpoint every service connects to")
    listen: str = _f("tcp/127.0.0.1:7447", "endpoint the router listens on (tcp/0.0.0.0:7447 for several hosts)")
    run: str = _f("default", "run name; every key expression starts with tandem/<run>/")
    max_message_bytes: int = _f(64 * 1024 * 1024, "larger messages are rejected")


@dataclass
class ScheduleConfig:
    mode: str = _f("async", "'async': both learners at once; 'alternating': paper Alg. 1")
    explorer_steps_per_iteration: int = _f(200_000, "N_e: explorer env steps per alternating iteration")
    initial_random_grids: int = _f(100_000, "grids the random explorer collects before co-training starts")


@dataclass
class LearnerConfig:
    checkpoint_dir: str = _f("runs/default/checkpoints", "where the learners checkpoint and resume")
    checkpoint_interval: float = _f(60.0, "seconds between periodic checkpoints")
    publish_interval: float = _f(5.0, "seconds between weight publications")


@dataclass
class EvalConfig:
    trials: int = _f(1000, "trials per evaluation")
    seed: int = _f(0, "seed; the same seed gives every method the same objects, poses and noise")
    workers: int = _f(0, "processes; 0 means all cores")
    sample_pictures: int = _f(16, "grids at termination saved as pictures")


@dataclass
class TandemConfig:
    seed: int = _f(0, "base seed of the run")
    world: WorldConfig = field(default_factory=WorldConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    discriminator: DiscriminatorTrainConfig = field(default_factory=DiscriminatorTrainConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


class ConfigError(ValueError):
    """A config file or override names an unknown field or gives a value of the wrong type."""


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = get_origin(hint)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected a boolean, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(float(value)) if "e" in value.lower() else int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.strip("()[] ").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(hint)
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    raise ConfigError(f"{where}: unsupported type {hint}")


# Fields that older config files may still hold: accepted with a warning and ignored, so that a
# run directory written by an earlier version resumes. Each says what replaced it.
RETIRED_FIELDS: dict[str, str] = {
    "discriminator.holdout_capacity": "the held-out split is discriminator.test_fraction of the buffer's "
                                      "episodes, inside buffer.capacity",
}


def _apply(obj: Any, values: dict[str, Any], prefix: str) -> None:
    hints = get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in values.items():
        where = f"{prefix}{key}"
        if where in RETIRED_FIELDS:
            logging.getLogger("tandem.config").warning("config field '%s' is no longer used: %s",
                                                       where, RETIRED_FIELDS[where])
            continue
        if key not in names:
            raise ConfigError(f"unknown config field '{where}'; known: {sorted(names)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"'{where}' is a section; give it a table of fields")
            _apply(current, value, f"{where}.")
        else:
            setattr(obj, key, _coerce(value, hints[key], where))


PRESETS: dict[str, dict[str, Any]] = {
    # Minutes on a laptop: tiny nets, few envs, short buffer; proves the plumbing.
    "smoke": {
        "network": {"discriminator_arch": "tiny", "explorer_arch": "tiny"},
        "world": {"max_actions": 300},
        "ppo": {"num_envs": 4, "steps_per_env": 32, "total_steps": 200_000},
        "discriminator": {"batch_size": 64},
        "buffer": {"capacity": 50_000, "min_size_to_sample": 200, "samples_per_insert": 4.0},
        "actor": {"num_envs": 4, "publish_grids_every": 64, "segment_length": 32, "metrics_interval": 1.0},
        "schedule": {"explorer_steps_per_iteration": 5_000, "initial_random_grids": 500},
        "learner": {"checkpoint_interval": 15.0, "publish_interval": 2.0},
    },
    # The paper's settings, for a GPU machine.
    "paper": {
        "network": {"discriminator_arch": "paper", "explorer_arch": "paper"},
        "schedule": {"mode": "alternating"},
        "actor": {"num_envs": 16},
    },
    # What trains best on a 2-core CPU: cheap nets so the env, not inference, sets the pace.
    "cpu2": {
        "network": {"discriminator_arch": "small", "explorer_arch": "ego"},
        "ppo": {"num_envs": 16, "steps_per_env": 128, "total_steps": 20_000_000},
        "discriminator": {"batch_size": 128},
        "buffer": {"capacity": 1_000_000, "min_size_to_sample": 5_000, "samples_per_insert": 2.0},
        "actor": {"num_envs": 16},
        "schedule": {"initial_random_grids": 20_000},
    },
    # The cheap pair, evaluated incrementally (common.incremental): an actor steps 128 envs at
    # about half the bare env's speed, so far more experience per CPU-second than cpu2, from
    # smaller nets. Segments of 32 steps keep each one near 15 MB of grids.
    "fast": {
        "network": {"discriminator_arch": "sparse", "explorer_arch": "window"},
        "ppo": {"num_envs": 128, "steps_per_env": 32, "total_steps": 100_000_000},
        "discriminator": {"batch_size": 128},
        "buffer": {"capacity": 1_000_000, "min_size_to_sample": 5_000, "samples_per_insert": 2.0},
        "actor": {"num_envs": 128, "segment_length": 32},
        "schedule": {"initial_random_grids": 20_000},
    },
}


def build_config(
    preset: str | None = None,
    toml_path: str | Path | None = None,
    overrides: list[str] | None = None,
) -> TandemConfig:
    """Preset, then TOML file, then `section.field=value` overrides."""
    config = TandemConfig()
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset '{preset}'; known: {sorted(PRESETS)}")
        _apply(config, PRESETS[preset], "")
    if toml_path:
        try:
            with open(toml_path, "rb") as handle:
                data = tomllib.load(handle)
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ConfigError(f"cannot read config {toml_path}: {error}") from error
        data.pop("preset", None)
        _apply(config, data, "")
    for override in overrides or []:
        if "=" not in override:
            raise ConfigError(f"override '{override}' must look like section.field=value")
        dotted, value = override.split("=", 1)
        parts = dotted.strip().split(".")
        nested: dict[str, Any] = {parts[-1]: value}
        for part in reversed(parts[:-1]):
            nested = {part: nested}
        _apply(config, nested, "")
    return config


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def to_toml(config: TandemConfig) -> str:
    return tomli_w.dumps(to_dict(config))


def field_help(config_type: type = TandemConfig, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted name, default, help) for every leaf field, for docs and --help."""
    rows: list[tuple[str, Any, str]] = []
    instance = config_type()
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            rows.extend(field_help(type(value), f"{prefix}{f.name}."))
        else:
            rows.append((f"{prefix}{f.name}", value, f.metadata.get("help", "")))
    return rows
