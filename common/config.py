"""Every parameter of tandem, typed, with its default and its help, in one place.

A deployment is described by one `TandemConfig`. It is built from a preset, then a TOML file,
then command-line overrides of the form ``section.field=value``, each layer replacing what the one
before set. Defaults are the paper's or its authors' reference values unless a comment says why
not. Help strings live in `field(metadata={"help": ...})` so that `tandem config --help-fields`
and the docs read from the same source.

The names a setting takes from a user (explorers, discriminators, network architectures) are
declared in `common.registry`, which imports nothing, so that this module stays cheap to import
(the launcher and the router load it and never torch or PyBullet).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import tomli_w

from common.registry import (architectures_of, fixed_explorers, learned_explorers, spoken_list, teachers,
                             template_architectures, training_episode_judges)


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


# discriminator.start values (common.training.learners).
DISCRIMINATOR_STARTS = ("scratch", "geometry")
# world.sensor values: the models of common.sim.sensors (named here, the floor below every room).
SENSOR_MODELS = ("nominal", "contact-offset", "position-bias", "object-shift", "flips-2pct", "combined", "mixed")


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
    sensor: str = _f("nominal", "sensor-error model (common.sim.sensors): 'nominal' (the simulator's contact and "
                                "sensor_noise flips), 'contact-offset' (contact +-1.5 mm early or late), "
                                "'position-bias' (finger 1-2 mm off), 'object-shift' (a touch pushes the object "
                                "1 mm), 'flips-2pct', 'combined' (all four), or 'mixed' (one of them per episode)")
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
    discriminator: str = _f("learned", "what ends an episode: 'learned' (the co-trained CNN discriminator, above "
                                       "confidence_threshold; the discriminator learner runs), 'icp' (PPO-ICP: the "
                                       "ICP matcher inside each actor, above the same threshold; no discriminator "
                                       "learner), 'all-in-one' (the explorer's own prediction actions, one per "
                                       "object beside its 4 moves; a prediction ends the episode, reward 1 only "
                                       "when right; no discriminator learner)")


@dataclass
class BayesConfig:
    """The `bayes` discriminator (common/agents/bayes.py): an exact posterior on a grid of poses."""

    yaws: int = _f(72, "hypothesised yaws per object, the centres of equal arcs of world.yaw_range_deg")
    shifts: int = _f(5, "hypothesised shifts per axis, the centres of equal bins of world.translate_range")
    yaw_subsamples: int = _f(4, "yaws spread over each hypothesis's arc; its map is the share of its "
                                "subsampled poses touching each cell (1 and shift_subsamples 1: one pose's "
                                "binary map)")
    shift_subsamples: int = _f(2, "shifts per axis spread over each hypothesis's bin, likewise")
    mismatch: float = _f(0.002, "model-mismatch floor: chance that a cell's truth differs from a hypothesis's "
                                "map for reasons it does not know (the pose between subsamples, mesh "
                                "tessellation); each reading of the cell then flips with the sensor noise")
    refine_above: float = _f(0.9, "when an env's object posterior on the grid exceeds this, it is replaced by one "
                                  "refined on continuous poses near the surviving hypotheses (1 never refines)")
    refine_cells: int = _f(16, "refinement: the most probable hypotheses per surviving object whose cells are searched")
    refine_rounds: int = _f(8, "refinement: rounds of halving the most likely leaves of each object's cells")
    refine_splits: int = _f(16, "refinement: leaves halved per object and round (each into 8)")
    refine_update_rounds: int = _f(2, "refinement: rounds after each later reading, on the leaves kept from "
                                      "the episode's earlier refinements (refine_rounds for the first)")
    refine_max_leaves: int = _f(8000, "refinement: beyond this many leaves an episode's refinement starts again "
                                      "from the grid's cells (long episodes whose posterior stays broad)")
    refine_mismatch: float = _f(0.0005, "refinement: floor on a read cell's chance of either truth at an exact pose; "
                                        "PyBullet's measured contact curve is 0 or 1 away from the outline, and the "
                                        "floor keeps one surprise there from ruling the pose out")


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
    reward: str = _f("confident", "'confident': the paper's 1 when the discriminator first exceeds the threshold, "
                                  "right or wrong; 'correct': 1 only when its prediction then is right (the label "
                                  "is known in training), so the explorer gains nothing from fooling it")
    true_class_gain: float = _f(0.0, "weight of a dense reward beside the end's: each move also pays this x "
                                     "the rise, across the move, of the discriminator's probability of the "
                                     "true object (known in training). Over an episode it sums to the "
                                     "probability's total rise, so it cannot be farmed; 0 is the paper's "
                                     "sparse reward")
    teacher: str = _f("", "kickstart the explorer from a fixed explorer ('edge'): the actors "
                          "record that explorer's move in every state the policy visits, and each PPO update adds "
                          "teacher_coef x the cross-entropy of the policy against it, fading to 0 over "
                          "teacher_updates updates (Schmitt et al. 2018, kickstarting); '' is the paper's PPO")
    teacher_coef: float = _f(1.0, "weight of the teacher's cross-entropy at explorer version 0")
    teacher_updates: int = _f(600, "explorer versions over which the teacher's weight fades linearly to 0; "
                                   "from then on the actors stop asking it and the loss is plain PPO")


@dataclass
class DiscriminatorTrainConfig:
    learning_rate: float = _f(1e-3, "Adam learning rate (a fresh Adam each alternating iteration)")
    batch_size: int = _f(64, "samples per gradient step")
    epochs_per_iteration: int = _f(15, "N_d: epochs per alternating iteration (paper: 15)")
    quarter_turns: bool = _f(False, "train on each grid turned by a random multiple of 90 degrees about the "
                                    "object's centre, an exact symmetry of the task (the paper did not)")
    test_fraction: float = _f(0.2, "share of the buffer's episodes whose grids are held out for accuracy "
                                   "(authors: 80/20 split); they are evicted with the rest, oldest first")
    start: str = _f("scratch", "what a fresh discriminator (no checkpoint to resume) starts from: 'scratch' "
                               "(its architecture's own initialisation) or 'geometry' (posemix and posemix-shifts: each "
                               "object's template starts as the known polygon's contact map, "
                               "common.training.geometric_prior; training then fits it to the sensor)")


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
    metrics_interval: float = _f(2.0, "seconds between the buffer's metrics messages")


@dataclass
class ActorConfig:
    num_envs: int = _f(8, "environments stepped in one actor process, inference batched over them")
    publish_grids_every: int = _f(256, "grids per published batch")
    segment_length: int = _f(128, "steps per env in one published PPO segment")
    metrics_interval: float = _f(2.0, "seconds between metrics messages")
    weights_poll: float = _f(0.5, "seconds between checks for newer weights (notices also wake it)")
    incremental_inference: bool = _f(True, "evaluate 'window' explorers and 'sparse' discriminators with "
                                           "common.nets.incremental (same outputs, far cheaper); false: torch")
    explorer: str = _f("ppo", "what drives the actors' episodes: 'ppo' (the policy being trained; the explorer "
                              "learner runs) or a fixed explorer, 'random', 'not-go-back', 'info-gain' (over the "
                              "current discriminator) or 'edge': then only the discriminator trains, on that "
                              "explorer's grids, as the authors' train_discriminator_with_fixed_explorer.py")
    guest_envs: int = _f(0, "extra envs per actor driven by fixed explorers (actor.guest_explorers, one per episode "
                            "in turn) beside the policy's: their grids train the discriminator on other paths than "
                            "its own explorer's; they make no PPO segments")
    guest_explorers: tuple[str, ...] = _f(("random", "not-go-back", "info-gain", "edge"),
                                          "the fixed explorers that drive the guest envs, in turn")


@dataclass
class TransportConfig:
    router: str = _f("tcp/127.0.0.1:7447", "endpoint every service connects to")
    listen: str = _f("tcp/127.0.0.1:7447", "endpoint the router listens on (tcp/0.0.0.0:7447 for several hosts)")
    run: str = _f("default", "run name; every key expression starts with tandem/<run>/")
    router_metrics_interval: float = _f(2.0, "seconds between the router's metrics messages")
    max_message_bytes: int = _f(64 * 1024 * 1024, "larger messages are rejected")
    shared_memory: bool = _f(False, "zenoh's shared memory between the processes of one host, for messages over "
                                    "3 KB. Off: each publishing process maps a 64 MiB pool into every process it "
                                    "sends to, which keeps it after the publisher dies, so each restarted service "
                                    "grew the router and its peers by about 67 MiB (docs/reliability.md); loopback "
                                    "TCP carries far more than the actors send")
    # Zenoh's own security, all off by default (plain loopback on one machine); `tandem certs`
    # makes development files for every field below. deploy/README.md says how to turn it on.
    tls_ca: str = _f("", "TLS: CA certificate (PEM) that verifies the router's certificate (and, with "
                         "tls_mutual, the clients'); endpoints must then be tls/HOST:PORT")
    tls_certificate: str = _f("", "TLS: this machine's certificate (PEM): the router's listen certificate; "
                                  "with tls_mutual also the client certificate of the services")
    tls_private_key: str = _f("", "TLS: private key (PEM) of tls_certificate")
    tls_mutual: bool = _f(False, "TLS: the router also demands a client certificate signed by tls_ca (mTLS)")
    users_file: str = _f("", "router: zenoh user/password dictionary, one user:password a line; when set, "
                             "every client must log in")
    credentials_file: str = _f("", "services: user:password lines; each service logs in as the user named "
                                   "after its role (actor, buffer, learner-explorer, learner-discriminator, evaluator, "
                                   "observer), or as the file's only user")
    access_control: bool = _f(False, "router: enforce tandem's access rules by user name (needs users_file): "
                                     "only learners publish or serve weights, actors publish data and metrics")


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
    metrics_interval: float = _f(2.0, "seconds between each learner's metrics messages")
    request_timeout: float = _f(3.0, "seconds the discriminator learner waits for the buffer's sample reply")
    holdout_interval: float = _f(30.0, "async: seconds between the discriminator's held-out accuracy measurements")
    holdout_samples: int = _f(2048, "held-out grids per accuracy measurement")
    fetch_grids: int = _f(2048, "alternating: grids per sample request (several batches; async asks one batch "
                                "at a time)")


@dataclass
class EvalConfig:
    """`tandem eval` and `tandem sweep noise` (and `common.evaluation.trials.EvalSpec`, whose defaults
    these are; its noise, threshold, action cap and object set are world's, episode's and objects')."""

    trials: int = _f(1000, "trials per evaluation")
    seed: int = _f(0, "seed; the same seed gives every method the same objects, poses and noise")
    workers: int = _f(0, "processes; 0 means all cores")
    envs_per_worker: int = _f(8, "environments stepped together in one process, explorer and discriminator batched")
    device: str = _f("cpu", "torch device of the networks: 'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'")
    sample_pictures: int = _f(16, "grids at termination saved as pictures")
    sweep_noises: tuple[float, ...] = _f(
        (0.006, 0.01, 0.013, 0.016, 0.02, 0.025),
        "sensor noises of `tandem sweep noise`, one evaluation each (the paper's noise figure: 0.6% to 2.5%)",
    )


@dataclass
class EvaluatorConfig:
    """`tandem evaluator`: greedy trials of the newest weights during training, as metrics."""

    enabled: bool = _f(True, "`tandem train` starts one evaluator")
    interval: float = _f(120.0, "seconds from the start of one evaluation to the next (later when one takes "
                                "longer; skipped while neither weight version changed)")
    trials: int = _f(100, "paired trials per evaluation (greedy ppo explorer + cnn discriminator, as tandem eval; "
                                 "with a fixed explorer, ICP or all-in-one: what the actors use)")
    seed: int = _f(0, "trial seed, the same every time so that versions compare (0: the first trials of "
                      "`tandem eval --seed 0`)")
    envs: int = _f(16, "environments stepped together in the evaluator's one process")
    nice: int = _f(10, "added to the evaluator's OS niceness, so that actors and learners come first")
    metrics_interval: float = _f(5.0, "seconds between the evaluator's metrics messages")


@dataclass
class TandemConfig:
    seed: int = _f(0, "base seed of the run")
    world: WorldConfig = field(default_factory=WorldConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    bayes: BayesConfig = field(default_factory=BayesConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    discriminator: DiscriminatorTrainConfig = field(default_factory=DiscriminatorTrainConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)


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
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]: any length, every item an X
            return tuple(_coerce(v, args[0], where) for v in value)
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


def actor_explorers() -> tuple[str, ...]:
    """The values of actor.explorer: the policy the explorer learner trains, or a fixed explorer
    (common/registry.py declares both), whose grids train the discriminator alone."""
    return (*learned_explorers(), *fixed_explorers())


def episode_discriminators() -> tuple[str, ...]:
    """The values of episode.discriminator: the co-trained network, a declared discriminator that
    can judge training episodes without weights (ICP), or the explorer's own predictions."""
    return ("learned", *training_episode_judges(), "all-in-one")


# An all-in-one explorer's actions travel as int8 (common.transport.wire.Segment): 4 moves + one per object.
MAX_ALL_IN_ONE_OBJECTS = 127 - 4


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
        "evaluator": {"interval": 30.0, "trials": 20, "envs": 4},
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
    # The cheap pair, evaluated incrementally (common.nets.incremental): an actor steps 128 envs at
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
    # The fast pair with the explorer rewarded only for confident ends that are right, so that
    # it gains nothing from grids that fool the discriminator. Quarter-turned training grids
    # (discriminator.quarter_turns) were tried too and left off: the discriminator grew
    # confident so much later that episodes stayed 3-5 times longer for the first 30 minutes
    # and the explorer did not learn (docs/results.md; that run also shared its CPU with other
    # work, so the comparison is not clean).
    "quality": {
        "network": {"discriminator_arch": "sparse", "explorer_arch": "window"},
        "ppo": {"num_envs": 128, "steps_per_env": 32, "total_steps": 100_000_000, "reward": "correct"},
        "discriminator": {"batch_size": 128},
        "buffer": {"capacity": 1_000_000, "min_size_to_sample": 5_000, "samples_per_insert": 2.0},
        "actor": {"num_envs": 128, "segment_length": 32},
        "schedule": {"initial_random_grids": 20_000},
    },
    # The quality preset with the explorer kickstarted by the edge follower: for its first
    # versions PPO also imitates the follower's move in the states the policy visits, fading out.
    # Contour following is what the from-scratch runs took 50-80 minutes to discover, or never
    # did (docs/results.md); here it is there from the first minutes. The teacher, not the
    # entropy bonus, makes the early exploration, so the bonus is CleanRL's 0.01: at the
    # paper's 0.05 the policy's entropy rose from 0.1 to 0.85 once the teacher had faded, and
    # greedy success fell from 0.93-0.98 to 0.90-0.92.
    "kickstart": {
        "network": {"discriminator_arch": "sparse", "explorer_arch": "window"},
        "ppo": {"num_envs": 128, "steps_per_env": 32, "total_steps": 100_000_000, "reward": "correct",
                "ent_coef": 0.01, "teacher": "edge", "teacher_coef": 1.0, "teacher_updates": 600},
        "discriminator": {"batch_size": 128},
        "buffer": {"capacity": 1_000_000, "min_size_to_sample": 5_000, "samples_per_insert": 2.0},
        "actor": {"num_envs": 128, "segment_length": 32},
        "schedule": {"initial_random_grids": 20_000},
    },
    # The paper's fixed-explorer baselines (Random-walk, Not-go-back, Info-gain, Edge-follower), one
    # preset per fixed explorer that common/registry.py declares: a discriminator trained on the
    # grids of one fixed explorer, no explorer learner. The discriminator's settings are the
    # quality preset's, so the rows compare with TANDEM's.
    **{f"fixed-{explorer}": {
        "network": {"discriminator_arch": "sparse", "explorer_arch": "window"},
        "discriminator": {"batch_size": 128},
        "buffer": {"capacity": 1_000_000, "min_size_to_sample": 5_000, "samples_per_insert": 2.0},
        "actor": {"num_envs": 128, "explorer": explorer},
    } for explorer in fixed_explorers()},
    # The paper's PPO-ICP: the window explorer trained against ICP, which runs inside the actors
    # (it is judged only when a contact changes, a few ms each); no discriminator learner.
    "ppo-icp": {
        "network": {"explorer_arch": "window"},
        "episode": {"discriminator": "icp"},
        "ppo": {"num_envs": 128, "steps_per_env": 32, "total_steps": 100_000_000},
        "actor": {"num_envs": 128, "segment_length": 32},
    },
    # The paper's All-in-one: one window explorer with 4 moves and a prediction per object; a
    # prediction ends the episode, reward 1 when it is right. No discriminator learner.
    "all-in-one": {
        "network": {"explorer_arch": "window"},
        "episode": {"discriminator": "all-in-one"},
        "ppo": {"num_envs": 128, "steps_per_env": 32, "total_steps": 100_000_000},
        "actor": {"num_envs": 128, "segment_length": 32},
    },
}


def _derived(base: str, changes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Preset `base` with `changes` laid over it, section by section."""
    merged = {section: dict(fields) for section, fields in PRESETS[base].items()}
    for section, fields in changes.items():
        merged.setdefault(section, {}).update(fields)
    return merged


# `kickstart` resumed with grids from other explorers and sensor errors, so that the discriminator
# trusts itself on any grid, not only its own explorer's (issue 17; docs/results.md): 48 guest envs
# (random, not-go-back, info-gain in turn; the policy already walks like the edge follower), one
# sensor-error model drawn per episode, and grids turned by quarter turns.
PRESETS["transfer"] = _derived("kickstart", {
    "discriminator": {"quarter_turns": True},
    "actor": {"guest_envs": 48, "guest_explorers": ("random", "not-go-back", "info-gain")},
    "world": {"sensor": "mixed"},
})


# `transfer` with the "posemix" discriminator (common/nets/posemix.py): learned object templates
# scored at every yaw, so that what a reading means follows from the pose, whoever chose where to
# read (issue 17). Quarter turns are off: the net is already equivariant to them, and np.rot90
# turns the grid about a point half a cell from the centre the templates turn about.
PRESETS["posemix"] = _derived("transfer", {
    "network": {"discriminator_arch": "posemix"},
    # Its parameters are logits of contact probabilities, a few units apart; at 1e-3 a template
    # takes thousands of steps to move that far.
    # Templates start from the known polygons (discriminator.start): from blobs, 30 minutes of
    # co-training left them at 0.59 success under not-go-back where geometry alone gives 0.82.
    "discriminator": {"quarter_turns": False, "learning_rate": 0.01, "start": "geometry"},
})


# `posemix` whose hypotheses also hold the object's shift (network.discriminator_arch =
# "posemix-shifts", common/nets/posemix.py): from the polygons alone it is right on 0.99 of its
# explorer's and of not-go-back's trials (docs/results.md). Its training step costs about 1 s
# whatever the batch (its 6,480-hypothesis table, not the grids, is the cost), so it learns from
# batches of 1024: about as many grids a second as posemix's batches of 128 gave.
PRESETS["posemix-shifts"] = _derived("posemix", {
    "network": {"discriminator_arch": "posemix-shifts"},
    "discriminator": {"batch_size": 1024},
})


# `posemix-shifts` with a dense reward beside the end's (ppo.true_class_gain): each move also pays
# half the rise of the discriminator's probability of the true object. Resumed for 45 minutes on
# models/posemix-shifts' run it cut the explorer's mean actions from 46 to 42 at 0.5% noise
# (docs/results.md); the paper's sparse reward alone is `posemix-shifts`.
PRESETS["posemix-shifts-dense"] = _derived("posemix-shifts", {
    "ppo": {"true_class_gain": 0.5},
})


def preset_help() -> str:
    """The --preset help of every command, listing PRESETS as defined (none left out, none stale)."""
    return f"config preset: {', '.join(PRESETS)}"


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
        except UnicodeDecodeError as error:
            raise ConfigError(f"cannot read config {toml_path}: it is not UTF-8 text "
                              f"(byte {error.start}: {error.reason})") from None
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
    validate(config)
    return config


# --------------------------------------------------------------------------------------------
# Validation: one pass over the whole config, before any service starts.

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


REWARDS = ("confident", "correct")  # the values of ppo.reward


def teacher_weight(config: PPOConfig, explorer_version: int) -> float:
    """The weight of the teacher's cross-entropy for the update that makes `explorer_version` + 1
    (and whether the actors acting with `explorer_version` ask the teacher at all: only while it
    is above 0). Linear from ppo.teacher_coef at version 0 to 0 at ppo.teacher_updates."""
    if not config.teacher or config.teacher_updates <= 0:
        return 0.0
    return config.teacher_coef * max(0.0, 1.0 - explorer_version / config.teacher_updates)


def trains_explorer(config: TandemConfig) -> bool:
    """Whether this config trains a PPO explorer (the explorer learner runs, actors send segments)."""
    return config.actor.explorer in learned_explorers()


def trains_discriminator(config: TandemConfig) -> bool:
    """Whether this config trains a discriminator (its learner runs, actors send labelled grids)."""
    return config.episode.discriminator == "learned"


def trained_kinds(config: TandemConfig) -> tuple[str, ...]:
    """The weight kinds a run with this config trains, hence publishes: what actors and the
    evaluator fetch, and which learners `tandem train` starts."""
    return tuple(kind for kind, trained in (("explorer", trains_explorer(config)),
                                            ("discriminator", trains_discriminator(config))) if trained)


def episode_judge(config: TandemConfig) -> str | None:
    """The discriminator that ends training episodes in place of the learned one (PPO-ICP's
    'icp'), as `make_discriminator` names it; None when the learned one or all-in-one does."""
    name = config.episode.discriminator
    return name if name in training_episode_judges() else None


def all_in_one(config: TandemConfig) -> bool:
    """Whether the explorer predicts the object itself (the paper's All-in-one baseline)."""
    return config.episode.discriminator == "all-in-one"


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
    number("evaluator.trials", 1)
    number("evaluator.seed", 0)
    number("evaluator.envs", 1)
    number("evaluator.nice", 0, 19)
    number("evaluator.metrics_interval", 0, lo_open=True)
    if problems:
        raise ConfigError("invalid config:\n  " + "\n  ".join(problems) if len(problems) > 1
                          else f"invalid config: {problems[0]}")
    return config


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def to_toml(config: TandemConfig, *, for_display: bool = False) -> str:
    """The config as TOML; `for_display` prints floats short (`display_floats`), for people.
    Files that services load keep every bit (the default)."""
    data = to_dict(config)
    return tomli_w.dumps(display_floats(data) if for_display else data)


def preset_file_text(name: str) -> str:
    """deploy/configs/<name>.toml: the preset resolved in full, floats exact (`tandem config
    --write-presets deploy/configs` writes them all)."""
    return to_toml(build_config(name))


def display_floats(value: Any) -> Any:
    """`value` with every float in it (also in dicts, lists, tuples) rounded to 12 significant
    digits, for display: the finger height 0.05 + 0.05 + 0.0185 * 0.25 is stored as
    0.10462500000000001 and shown as 0.104625."""
    if isinstance(value, float):
        return float(f"{value:.12g}")
    if isinstance(value, dict):
        return {key: display_floats(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(display_floats(item) for item in value)
    return value


def missing_fields(data: dict[str, Any], config_type: type = TandemConfig, prefix: str = "") -> list[str]:
    """Dotted names of the fields of `config_type` that `data` (a parsed TOML file) lacks. A file
    written by `to_toml` has every one, so a saved config that lacks some was cut short: read as
    it is, the missing fields would silently take their defaults, not the run's values."""
    missing: list[str] = []
    instance = config_type()
    for f in dataclasses.fields(instance):
        if f.name not in data:
            missing.append(f"{prefix}{f.name}")
            continue
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value) and isinstance(data[f.name], dict):
            missing.extend(missing_fields(data[f.name], type(value), f"{prefix}{f.name}."))
    return missing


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
