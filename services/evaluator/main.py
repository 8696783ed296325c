"""`tandem evaluator`: greedy trials of the newest weights, every so often, published as metrics.

One job: show how good the policy being trained is, as `tandem eval` would measure it, while it
trains. The evaluator

- fetches the newest explorer and discriminator weights the way actors do (a `WeightsClient`
  per kind: version notices, then a `get()` on the learner's weights queryable), checks each
  against the run's architectures and object set, and decodes it on the fetch thread;
- every `evaluator.interval` seconds, when either version changed since the last evaluation,
  writes the pair as checkpoints into a private temporary directory and runs
  `common.evaluation.trials.evaluate` on them: `evaluator.trials` paired trials of the greedy `ppo`
  explorer and the `cnn` discriminator, seed `evaluator.seed`, the run's sensor noise, action
  limit and confidence threshold, one worker, `evaluator.envs` envs. The same seed every time,
  so two versions meet the same objects, poses and noise, and the figures compare;
- evaluates what the run trains, with what its actors use (`evaluated_methods`): a fixed
  explorer (`actor.explorer`) with the newest `cnn` discriminator; `ppo` with `icp` for PPO-ICP;
  the `all-in-one` explorer alone. It then fetches only the kind that is trained;
- publishes, beside the heartbeat fields, the last evaluation: greedy success, mean actions and
  explored cells, the weight versions evaluated, and `elapsed_s`, the run's wall time when the
  evaluation began (from `--started`, which `tandem train` sets to its own start; otherwise the
  evaluator's start).

It stays out of the way of training: one process, one torch thread, the evaluation on a thread
of its own (so heartbeats keep coming), and its niceness raised by `evaluator.nice`. A stop
request ends an evaluation between two steps; the unfinished one is not reported.

It keeps up with training: an evaluation still running `evaluator.give_up_after` seconds after
it began, while newer weights wait, is given up (counted in `evaluations_given_up`, not
reported) and the newest pair evaluated at once. Why: an early pair rarely stops before the
action limit, and the first evaluation of a 60-minute run, on v1 weights, took 9 minutes, so
the minutes to 0.95 success could not be told apart from 9. Never two in a row, so that an
evaluation finishes however fast the weights change.

    tandem evaluator --connect tcp/HOST:7447 --run NAME --config runs/NAME/config.toml
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config.modes import all_in_one, episode_judge, trained_kinds
from common.config.schema import TandemConfig
from common.evaluation.all_in_one import ALL_IN_ONE, NO_DISCRIMINATOR
from common.evaluation.trials import EvalSpec, evaluate
from common.transport.metrics_schema import EVALUATOR as EVALUATOR_METRICS
from common.transport.weights_client import WeightsClient
from common.transport.keys import WEIGHT_KINDS
from common.transport.messages import Weights
from services.base import Service, add_common_arguments, run_service

log = logging.getLogger("tandem.evaluator")


def _lower_session_group_priority(niceness: int) -> None:
    """Where Linux schedules by autogroup (one group per session, the default on most distros),
    a process's nice value only ranks it within its own session, and `tandem train` starts each
    service in a session of its own: the group's nice must be lowered too, or the evaluator takes
    a full share of the CPU from the actors and learners. Nothing to do elsewhere."""
    try:
        with open("/proc/self/autogroup", "w") as handle:
            handle.write(str(niceness))
    except OSError:
        pass


def _restore_priority() -> None:
    """Back to normal priority for the exit, where the system lets a process raise its priority
    again (root, or an RLIMIT_NICE that allows it): at niceness 10 in a session group of
    niceness 10, on a machine loaded 10-20 deep, the evaluator's exit outlasted the launcher's
    grace period and it was SIGKILLed. What it does once stopping is short, and no longer
    competes with training, which is stopping too. Elsewhere it stays low, as before."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:
        return
    _lower_session_group_priority(0)


class _Halt:
    """What `evaluate` asks between two steps: stop (the service stops) or give up (newer weights)."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.given_up = threading.Event()

    def is_set(self) -> bool:
        return self.stop.is_set() or self.given_up.is_set()


@dataclass
class _Decoded:
    """Weights fetched and decoded on a fetch thread, waiting for the next evaluation."""

    version: int
    arch: str
    num_classes: int
    state_dict: dict
    published_at: float


def evaluated_methods(config: TandemConfig) -> tuple[str, str]:
    """(explorer, discriminator) as `tandem eval` names them, for what this config trains."""
    if all_in_one(config):
        return ALL_IN_ONE, NO_DISCRIMINATOR
    discriminator = episode_judge(config) or "cnn"  # what ends the actors' episodes, else the learned CNN
    return config.actor.explorer, discriminator


class EvaluatorService(Service):
    name = "evaluator"

    def __init__(self, config: TandemConfig, instance_id: str | None = None, started: float | None = None) -> None:
        super().__init__(config, instance_id)
        self.settings = config.evaluator
        self.metrics_interval = self.settings.metrics_interval
        self.run_started = time.time() if started is None else float(started)
        self.state = "starting"
        self.evaluations = 0
        self.evaluations_given_up = 0
        self.evaluation_errors = 0
        self.last: dict[str, Any] | None = None  # the last finished evaluation
        self.progress_started: float | None = None  # wall clock when the running evaluation began
        self.weights_rejected = {kind: 0 for kind in WEIGHT_KINDS}
        self.niceness: int | None = None
        self._lock = threading.Lock()
        self._newest: dict[str, _Decoded] = {}
        self._arrived = threading.Event()
        self._halt = _Halt(self.stop_event)  # of the running evaluation
        self._evaluating: tuple[int, int] | None = None  # its (explorer, discriminator) versions
        self._gave_up_last = False  # the previous evaluation was given up: finish this one
        self._clients: dict[str, WeightsClient] = {}
        self._thread: threading.Thread | None = None
        self._workdir: Path | None = None
        self.object_set = config.objects.set
        self.fingerprint = ""
        self.kinds = trained_kinds(config)  # the weights to fetch: only what the run trains
        self.explorer, self.discriminator = evaluated_methods(config)

    # -- setup -----------------------------------------------------------------------------------
    def setup(self, session) -> None:
        # torch and the object meshes (trimesh), imported when the service starts: the launcher and
        # the tests import this module without them.
        import torch

        from common.sim.objects import load_object_set

        if self.settings.trials < 1:
            raise ValueError(f"evaluator.trials must be at least 1, got {self.settings.trials}")
        torch.set_num_threads(1)
        if self.settings.nice:
            try:
                self.niceness = os.nice(int(self.settings.nice))
                _lower_session_group_priority(self.niceness)
            except OSError as error:
                log.warning("could not lower this process's priority: %s", error)
        else:
            self.niceness = os.nice(0)
        object_set = load_object_set(self.object_set)
        self.fingerprint = object_set.fingerprint()
        self._num_classes = object_set.num_classes
        self._workdir = Path(tempfile.mkdtemp(prefix=f"tandem-evaluator-{os.getpid()}-"))
        for kind in self.kinds:
            self._clients[kind] = self.closing(WeightsClient(
                session, self.keys, kind, accept=self._on_weights,
                poll_interval=self.config.actor.weights_poll, max_bytes=self.config.transport.max_message_bytes,
                pinned=self.config.transport.pin_sources,
            ))
        self.state = "waiting for weights"
        self._thread = threading.Thread(target=self._evaluate_loop, name="evaluate", daemon=True)
        self._thread.start()
        log.info("evaluator %s: %s + %s, %d trials, seed %d, every %.0f s, objects %r, niceness %s", self.id,
                 self.explorer, self.discriminator, self.settings.trials, self.settings.seed, self.settings.interval,
                 self.object_set, self.niceness)

    # -- weights (fetch threads) -----------------------------------------------------------------
    def _expected_arch(self, kind: str) -> str:
        network = self.config.network
        return network.explorer_arch if kind == "explorer" else network.discriminator_arch

    def _on_weights(self, weights: Weights) -> None:
        """Check and decode fetched weights for the next evaluation; raises (the client then keeps
        the previous ones and counts the refusal) on another arch or object set, or bytes that do
        not decode (non-finite values included)."""
        from common.nets.checkpoint import state_dict_from_bytes  # torch: see setup

        notice = weights.notice
        kind = notice.kind
        problem = None
        if notice.arch != self._expected_arch(kind):
            problem = f"arch {notice.arch!r}, this run's is {self._expected_arch(kind)!r}"
        elif notice.object_set != self.object_set:
            problem = f"object set {notice.object_set!r}, this run's is {self.object_set!r}"
        elif kind == "discriminator" and notice.num_classes != self._num_classes:
            problem = f"{notice.num_classes} classes, the object set has {self._num_classes}"
        if problem is None:
            try:
                state_dict = state_dict_from_bytes(weights.data)
            except Exception as error:  # noqa: BLE001 - a bad payload must not kill the fetch thread
                problem = f"undecodable: {error}"
        if problem is not None:
            self.weights_rejected[kind] += 1
            log.error("%s weights v%d rejected: %s", kind, notice.version, problem)
            raise ValueError(f"{kind} weights v{notice.version}: {problem}")
        with self._lock:
            # The client hands over versions in the order it follows them (a restarted learner may
            # start below the old number: common.transport.versions), so the latest handed over wins.
            self._newest[kind] = _Decoded(notice.version, notice.arch, notice.num_classes, state_dict,
                                          notice.published_at)
        self._arrived.set()

    # -- evaluating (its own thread) -------------------------------------------------------------
    @staticmethod
    def _versions(pair: dict[str, _Decoded | None]) -> tuple[int, int]:
        """(explorer, discriminator) versions of a pair; 0 for the kind this run does not train."""
        return tuple(pair[kind].version if pair.get(kind) is not None else 0
                     for kind in ("explorer", "discriminator"))

    def _evaluate_loop(self) -> None:
        evaluated: tuple[int, int] | None = None
        next_due = 0.0
        while not self.stop_event.is_set():
            with self._lock:
                pair = {kind: self._newest.get(kind) for kind in self.kinds}
            if any(decoded is None for decoded in pair.values()):
                self.state = "waiting for weights"
                self._wait_for_weights()
                continue
            versions = self._versions(pair)
            if versions == evaluated:
                self.state = "waiting for new weights"
                self._wait_for_weights()
                continue
            wait = next_due - time.monotonic()
            if wait > 0:
                self.state = "waiting"
                self.stop_event.wait(wait)
                continue
            next_due = time.monotonic() + self.settings.interval
            self._halt = _Halt(self.stop_event)
            self._evaluating = versions
            try:
                result = self._evaluate(pair, self._halt)
            except Exception as error:  # noqa: BLE001 - e.g. weights that do not load: next time
                self.evaluation_errors += 1
                log.exception("evaluation of explorer v%d + discriminator v%d failed: %s", *versions, error)
                evaluated = versions  # the same pair would fail again
                continue
            finally:
                self.progress_started = None
                self._evaluating = None
            if result is None and self._halt.given_up.is_set() and not self.stop_event.is_set():
                self.evaluations_given_up += 1
                self._gave_up_last = True
                next_due = 0.0  # the newest pair at once
                continue
            if result is None:  # stopped part way
                break
            evaluated = versions
            self._gave_up_last = False
            with self._lock:
                self.last = result
                self.evaluations += 1
            log.info("evaluation %d: explorer v%d + discriminator v%d at %.1f min: success %.3f, "
                     "%.1f actions, %.1f explored (%d trials in %.0f s)", self.evaluations, *versions,
                     result["elapsed_s"] / 60, result["success"], result["actions_mean"],
                     result["explored_mean"], result["trials"], result["seconds"])
        self.state = "stopped"

    def _give_up_if_overtaken(self) -> None:
        """Give up the running evaluation once it has run `evaluator.give_up_after` seconds while
        newer weights wait, unless the one before it was given up (see the module's docstring)."""
        limit = self.settings.give_up_after
        began, evaluating = self.progress_started, self._evaluating
        if not limit or began is None or evaluating is None or self._gave_up_last or self._halt.given_up.is_set():
            return
        running = time.time() - began
        if running < limit:
            return
        with self._lock:
            newest = self._versions({kind: self._newest.get(kind) for kind in self.kinds})
        if newest == evaluating:
            return
        log.info("giving up the evaluation of explorer v%d + discriminator v%d after %.0f s: explorer v%d + "
                 "discriminator v%d wait", *evaluating, running, *newest)
        self._halt.given_up.set()

    def _wait_for_weights(self) -> None:
        self._arrived.wait(0.5)
        self._arrived.clear()

    def _checkpoint(self, kind: str, decoded: _Decoded) -> Path:
        """The decoded weights as a checkpoint file, for `tandem eval`'s loaders."""
        from common.nets.checkpoint import CheckpointMeta, save_checkpoint  # torch: see setup
        from common.nets.networks import build_network

        predictions = self._num_classes if kind == "explorer" and all_in_one(self.config) else 0
        module = build_network(kind, decoded.arch, decoded.num_classes if kind == "discriminator" else None,
                               predictions)
        module.load_state_dict(decoded.state_dict)
        meta = CheckpointMeta(kind=kind, arch=decoded.arch, object_set=self.object_set,
                              object_fingerprint=self.fingerprint, num_classes=self._num_classes,
                              version=decoded.version, steps=0, extra={"source": "evaluator"},
                              predictions=predictions)
        return save_checkpoint(self._workdir / f"{kind}.pt", module, meta)

    def _evaluate(self, pair: dict[str, _Decoded], halt: _Halt) -> dict[str, Any] | None:
        began = time.time()
        self.progress_started = began
        self.state = "evaluating"
        explorer = self._checkpoint("explorer", pair["explorer"]) if "explorer" in pair else None
        discriminator = self._checkpoint("discriminator", pair["discriminator"]) if "discriminator" in pair else None
        world = self.config.world
        spec = EvalSpec(
            explorer=self.explorer, discriminator=self.discriminator, objects=self.object_set,
            noise=world.sensor_noise, trials=self.settings.trials, seed=self.settings.seed,
            explorer_checkpoint=explorer and str(explorer), discriminator_checkpoint=discriminator and str(discriminator),
            threshold=self.config.episode.confidence_threshold,
            max_actions=world.max_actions, workers=1, envs_per_worker=self.settings.envs, sample_pictures=0,
            device="cpu",
        )
        summary = evaluate(spec, stop=halt)
        if self.stop_event.is_set() or summary["trials"] < spec.trials:  # stopped or given up part way
            return None
        return {
            "success": summary["success_rate"],
            "actions_mean": summary["actions_mean"],
            "actions_std": summary["actions_std"],
            "explored_mean": summary["explored_mean"],
            "ear_mean": summary["ear_mean"],
            "trials": summary["trials"],
            # 0: the kind this run does not train (a fixed explorer, ICP, all-in-one's own predictions)
            "explorer_version": pair["explorer"].version if "explorer" in pair else 0,
            "discriminator_version": pair["discriminator"].version if "discriminator" in pair else 0,
            "elapsed_s": max(0.0, began - self.run_started),
            "finished_at": time.time(),
            "seconds": time.time() - began,
        }

    # -- the loop --------------------------------------------------------------------------------
    def tick(self) -> bool:
        self.stop_event.wait(0.25)
        self._give_up_if_overtaken()
        return True

    def teardown(self) -> None:
        self.stop_event.set()
        _restore_priority()
        if self._thread is not None:
            # Briefly: the thread is a daemon and an unfinished evaluation is dropped anyway, while
            # the launcher's grace period (at most 9.5 s) must also cover this interpreter's exit.
            # On a loaded machine an info-gain step at low priority can take seconds, and an 8 s
            # wait here got the evaluator SIGKILLed at the end of a fixed-info-gain run.
            self._thread.join(2.0)
            if self._thread.is_alive():
                log.warning("the evaluation thread did not stop in time")
        if self._workdir is not None:
            shutil.rmtree(self._workdir, ignore_errors=True)

    # -- metrics ---------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        with self._lock:
            last = dict(self.last) if self.last else None
            newest = {kind: (d.version if d is not None else None) for kind, d in self._newest.items()}

        def finite(value: Any, digits: int = 4) -> float | None:
            return round(float(value), digits) if value is not None and math.isfinite(value) else None

        fields: dict[str, Any] = {
            "state": self.state,
            "method": f"{self.explorer} + {self.discriminator}",
            "evaluations": self.evaluations,
            "evaluations_given_up": self.evaluations_given_up,
            "trials": self.settings.trials,
            "seed": self.settings.seed,
            "interval_s": self.settings.interval,
            "niceness": self.niceness,
            "run_started": self.run_started,
            "evaluating_for_s": (None if self.progress_started is None
                                 else round(time.time() - self.progress_started, 1)),
            "newest_explorer_version": newest.get("explorer"),
            "newest_discriminator_version": newest.get("discriminator"),
            "weights_rejected": dict(self.weights_rejected),
            "evaluation_errors": self.evaluation_errors,
            "weights_clients": {kind: client.stats() for kind, client in self._clients.items()},
        }
        if last is not None:
            fields.update({
                "greedy_success": finite(last["success"]),
                "greedy_actions": finite(last["actions_mean"], 2),
                "greedy_actions_std": finite(last["actions_std"], 2),
                "greedy_explored": finite(last["explored_mean"], 2),
                "greedy_ear": finite(last["ear_mean"]),
                "explorer_version": last["explorer_version"],
                "discriminator_version": last["discriminator_version"],
                "elapsed_s": round(last["elapsed_s"], 1),
                "eval_seconds": round(last["seconds"], 1),
                "evaluated_at": last["finished_at"],
            })
        return EVALUATOR_METRICS.build(**fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--started", type=float, default=None, metavar="EPOCH_SECONDS",
                        help="wall-clock time (time.time()) the run started, for elapsed_s "
                             "(default: when this evaluator started; tandem train passes its own start)")


def run(args: argparse.Namespace) -> int:
    return run_service(lambda config, instance_id: EvaluatorService(config, instance_id, started=args.started), args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem evaluator", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
