"""The schema of every setting: one dataclass per section of `TandemConfig`, each field typed, with
its default and its help.

Defaults are the paper's or its authors' reference values unless a comment says why not. Help
strings live in `field(metadata={"help": ...})` so that `tandem config --fields` and the docs read
from the same source (`field_help`). The sets of values a text field takes that no registry
declares (world.sensor, discriminator.start, ppo.reward) are named here, beside their fields.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def _f(default: Any, help: str, **kwargs: Any) -> Any:
    if isinstance(default, (list, dict)):  # mutable defaults need a factory
        return field(default_factory=lambda: type(default)(default), metadata={"help": help}, **kwargs)
    return field(default=default, metadata={"help": help}, **kwargs)


def default_cache_dir() -> Path:
    """Where built meshes and URDFs go: $TANDEM_CACHE, else ~/.cache/tandem. Never ../shared."""
    return Path(os.environ.get("TANDEM_CACHE", Path.home() / ".cache" / "tandem"))


def default_reference_dir() -> Path:
    """The paper's objects and finger: $TANDEM_REFERENCE, else ../shared/reference beside the
    checkout, else beside the checkout it was cloned from (and so on, up a few clones), so that
    `git clone /path/to/tandem /tmp/x` finds them as its origin does. Where none holds them: the
    first place, which the loaders' errors then name."""
    env = os.environ.get("TANDEM_REFERENCE")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[2]  # this file is <checkout>/common/config/schema.py
    first = checkout.parent / "shared" / "reference"
    for _ in range(MAX_CLONE_HOPS):
        candidate = checkout.parent / "shared" / "reference"
        if candidate.is_dir():
            return candidate
        checkout = _local_origin(checkout)
        if checkout is None:
            break
    return first


MAX_CLONE_HOPS = 4


@functools.lru_cache(maxsize=8)
def _local_origin(checkout: Path) -> Path | None:
    """The checkout's git origin when it is a folder on this machine (asked of git once)."""
    try:
        url = subprocess.run(["git", "-C", str(checkout), "config", "--get", "remote.origin.url"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # no git, or not a git checkout
        return None
    path = Path(url.removeprefix("file://"))
    return path.resolve() if url and path.is_absolute() and path.is_dir() else None


# discriminator.start values (common.training.learners).
DISCRIMINATOR_STARTS = ("scratch", "geometry")
# world.sensor values: the models of common.sim.sensors (named here, the floor below every room).
SENSOR_MODELS = ("nominal", "contact-offset", "position-bias", "object-shift", "flips-2pct", "combined", "mixed")
# ppo.reward values (common.training.actor_core).
REWARDS = ("confident", "correct")
# What the `bayes` discriminator counts as evidence: every sensor reading, or the grid as it
# stands (the last reading of each revealed cell), which is all a grid-reading discriminator has.
BAYES_READINGS = ("all", "grid")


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
    readings: str = _f("all", "what it counts as evidence: 'all' every sensor reading, the re-readings of "
                              "known cells included (the limit for the readings); 'grid' the grid as it "
                              "stands, the last reading of each revealed cell (the limit for what a "
                              "discriminator that reads the grid is given)")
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
    pin_sources: bool = _f(True, "learners open their zenoh session with an id derived from the run and the "
                                 "weights kind, and every service follows weights only from that session: on a "
                                 "deployment without access control, another session that declares itself a "
                                 "weights source is still refused (common.transport.versions)")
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
    give_up_after: float = _f(240.0, "seconds after which a running evaluation is given up for newer weights, "
                                     "when newer have arrived and the one before was not given up too "
                                     "(0: never); early pairs rarely stop before the action limit")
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
