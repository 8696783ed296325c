"""The presets: named starting points of a config, each a table of the fields it changes from the
defaults (`common.config.schema`), section by section.

Several derive from another (`_derived`), so that a preset tried on top of one keeps what it
builds on. `build_config` lays a preset under the TOML file and the overrides;
`tandem config --write-presets deploy/configs` writes each one resolved in full.
"""

from __future__ import annotations

from typing import Any

from common.registry import fixed_explorers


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
# (docs/results.md); the paper's sparse reward alone is `posemix-shifts`. From scratch the
# edge-follower teacher fades over 300 explorer versions, not kickstart's 600: on a quiet machine
# the explorer passes v300 within 10 minutes, and the dense reward takes it below the teacher's
# action count only once the teacher is off (60 minutes: 41.5-42.0 actions, models/scratch60).
PRESETS["posemix-shifts-dense"] = _derived("posemix-shifts", {
    "ppo": {"true_class_gain": 0.5, "teacher_updates": 300},
})


def preset_help() -> str:
    """The --preset help of every command, listing PRESETS as defined (none left out, none stale)."""
    return f"config preset: {', '.join(PRESETS)}"

