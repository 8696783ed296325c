"""The driver's side of the protocol: a `Driver` (what a finger does) served over Zenoh.

A driver for a real arm subclasses `Driver` and fills in `start_trial`, `move` and `halt`
(`services/robot/skeleton.py` is a worked skeleton, `common.robot.sim_driver.SimDriver` the
simulated finger); `DriverServer` does the rest, the same for every driver:

* the command queryable is served by one thread, in order, so a move never overlaps another move
  or a trial start (a real arm does one thing at a time);
* the heartbeat and the stop queryables each have their own thread, so that a heartbeat is
  answered and a stop obeyed while a move is in progress. A stop sets `stop_event` (a move in
  progress sees it and ends with status fault), calls `Driver.halt` at once and latches: moves are
  refused until the next trial start;
* a dead man's switch: while a trial is on, a runner silent (no heartbeat, no command) for
  `deadman_s` seconds halts the finger as a stop would (the runner was killed or lost its link);
* a command that cannot be decoded is answered with an error reply naming what is wrong, logged
  (rate-limited) and counted in `malformed`; the server keeps serving.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from abc import ABC, abstractmethod
from typing import Any

import zenoh

from common.transport.driver_wire import (
    DriverStatus,
    EmergencyStop,
    Heartbeat,
    MoveCommand,
    MoveReply,
    StopAck,
    TrialReady,
    TrialStart,
    decode_command,
)
from common.transport.query import QueryServer
from common.transport.session import RateLimitedLog
from common.transport.codec import WireError
from common.transport.keys import Keys

log = logging.getLogger("tandem.robot.driver")

# What `Driver.move` returns to drop its reply: the server keeps the query unanswered (the runner
# sees no reply, as after a lost message) and lets it go at the next trial start. Fault injection only.
WITHHOLD_REPLY = object()


class Driver(ABC):
    """One finger: places trials, moves, halts. Called by `DriverServer` from its threads:
    `start_trial` and `move` from the command thread, one at a time; `halt` from the stop thread
    (or the dead man's switch) at any moment, also during a move."""

    cell: tuple[int, int]  # where the finger stands: an attribute or a property of the subclass

    def __init__(self) -> None:
        self.stop_event = threading.Event()  # set by a stop, cleared by the next trial start
        self.trial: int | None = None
        self.next_step = 0
        self.moving = False

    @abstractmethod
    def status(self) -> DriverStatus:
        """What the heartbeat answers (driver name, kind, state, object set...)."""

    @abstractmethod
    def start_trial(self, command: TrialStart) -> TrialReady:
        """Place the trial's object, bring the finger to `command.start`; answer when both are so."""

    @abstractmethod
    def execute(self, command: MoveCommand) -> MoveReply | object:
        """Make one checked move (the trial and step are right, no stop is latched) and read."""

    @abstractmethod
    def halt(self, reason: str) -> None:
        """Stop the finger now (thread-safe, quick: it is called while a move may be running)."""

    def state(self) -> str:
        if self.stop_event.is_set():
            return "stopped"
        if self.moving:
            return "moving"
        return "idle" if self.trial is None else "ready"

    def begin(self, command: TrialStart) -> TrialReady:
        self.stop_event.clear()
        self.trial, self.next_step = command.trial, 0
        reply = self.start_trial(command)
        if reply.status != "ok":
            self.trial = None
        return reply

    def move(self, command: MoveCommand, cell: tuple[int, int]) -> MoveReply | object:
        """The checks every driver makes before a move, then `execute`."""
        def fault(message: str) -> MoveReply:
            return MoveReply(trial=command.trial, step=command.step, status="fault", cell=cell, message=message)

        if self.stop_event.is_set():
            return fault("emergency stop engaged: moves are refused until the next trial start")
        if command.trial != self.trial:
            return fault(f"trial {command.trial} is not the trial on ({self.trial}); start it first")
        if command.step != self.next_step:
            return fault(f"step {command.step} out of order: expected step {self.next_step}")
        self.next_step += 1
        self.moving = True
        try:
            return self.execute(command)
        finally:
            self.moving = False


class DriverServer:
    """Serves `driver` on the robot keys of `keys` for driver name `name`."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, driver: Driver, *,
                 deadman_s: float = 10.0, log_interval: float = 5.0) -> None:
        self.driver = driver
        self.name = name
        self.deadman_s = deadman_s
        self.malformed = 0
        self.commands = 0
        self.stops = 0
        self.deadman_halts = 0
        self.withheld: list[Any] = []
        self._last_heartbeat = time.monotonic()
        self._log = RateLimitedLog(log, log_interval)
        self._closed = threading.Event()
        self._queryable = session.declare_queryable(keys.robot_command(name), zenoh.handlers.FifoChannel(16),
                                                    complete=True)
        self._command_key = keys.robot_command(name)
        self._command_thread = threading.Thread(target=self._serve_commands, name="robot:command", daemon=True)
        self._heartbeats = QueryServer(session, keys.robot_heartbeat(name), self._heartbeat, name="robot:heartbeat")
        self._stops = QueryServer(session, keys.robot_stop(name), self._stop, name="robot:stop")
        self._watchdog = threading.Thread(target=self._watch, name="robot:deadman", daemon=True)
        self._command_thread.start()
        self._watchdog.start()

    # -- the command queue, one at a time ----------------------------------------------------
    def _serve_commands(self) -> None:
        handler = self._queryable.handler
        while True:
            try:
                query = handler.recv()
            except Exception:  # noqa: BLE001 - the queryable was undeclared: we are closing
                return
            try:
                self._answer(query)
            except Exception as error:  # noqa: BLE001 - e.g. the runner went away
                self._log(logging.WARNING, "could not answer a command: %s", error)

    def _answer(self, query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        attachment = query.attachment.to_bytes() if query.attachment is not None else b""
        try:
            command = decode_command(payload, attachment)
        except WireError as error:
            self.malformed += 1
            self._log(logging.WARNING, "malformed command (%d so far): %s", self.malformed, error)
            with query:
                query.reply_err(str(error).encode("utf-8"))
            return
        self.commands += 1
        self._last_heartbeat = time.monotonic()  # a command is a sign of life as good as a heartbeat
        if isinstance(command, TrialStart):
            self.withheld.clear()  # replies held back by an injected drop go now, unanswered
            reply = self.driver.begin(command)
        else:
            reply = self.driver.move(command, self.driver.cell)
            if reply is WITHHOLD_REPLY:
                self.withheld.append(query)
                return
        payload, attachment = reply.replace(sender=self.name).encode()
        with query:
            query.reply(self._command_key, payload, attachment=attachment)

    # -- heartbeat, stop, dead man -----------------------------------------------------------
    def _heartbeat(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        Heartbeat.decode(payload, attachment)
        self._last_heartbeat = time.monotonic()
        return self.driver.status().replace(sender=self.name).encode()

    def _stop(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        stop = EmergencyStop.decode(payload, attachment)
        self.stops += 1
        self.driver.stop_event.set()
        self.driver.halt(stop.reason or "emergency stop")
        log.warning("emergency stop from %s: %s", stop.sender or "?", stop.reason or "(no reason given)")
        print(f"tandem robot: emergency stop from {stop.sender or '?'}: {stop.reason or '(no reason given)'}",
              flush=True)
        return StopAck(stopped=True, message="halted; moves refused until the next trial start",
                       sender=self.name).encode()

    def _watch(self) -> None:
        while not self._closed.wait(0.2):
            quiet = time.monotonic() - self._last_heartbeat
            driver = self.driver
            if driver.trial is not None and not driver.stop_event.is_set() and quiet > self.deadman_s:
                self.deadman_halts += 1
                driver.stop_event.set()
                driver.halt(f"no heartbeat from the runner for {quiet:.1f} s")
                log.warning("dead man's switch: no heartbeat for %.1f s during trial %s; halted", quiet, driver.trial)
                print(f"tandem robot: no heartbeat from the runner for {quiet:.1f} s: halted", flush=True)

    def stats(self) -> dict[str, int]:
        return {"commands": self.commands, "malformed": self.malformed, "stops": self.stops,
                "deadman_halts": self.deadman_halts, "heartbeat_errors": self._heartbeats.errors,
                "stop_errors": self._stops.errors}

    def close(self) -> None:
        self._closed.set()
        self.withheld.clear()
        with contextlib.suppress(Exception):
            self._queryable.undeclare()
        self._command_thread.join(2.0)
        self._heartbeats.close()
        self._stops.close()
        self._watchdog.join(2.0)

    def __enter__(self) -> DriverServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
