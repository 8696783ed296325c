"""The runner's side of the protocol: requests to one driver, with timeouts, and a heartbeat.

Every request is a zenoh query to the driver's queryable (`common.transport.driver_wire`). A
request that gets no good reply in time, an error reply, a reply that does not decode or that
answers another trial or step raises `DriverFault` with a message that says which: the runner
ends the trial there as a fault. The heartbeat runs on its own thread once a second; it keeps the
driver's dead man's switch from halting the finger and notes when the driver stops answering.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time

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
)
from common.transport.query import request
from common.transport.codec import WireError
from common.transport.keys import Keys

log = logging.getLogger("tandem.robot.client")


class DriverFault(RuntimeError):
    """The driver did not answer a request properly; the message says how."""


class DriverGone(DriverFault):
    """No driver answers at all (none serves the key): killed, not started, or another --run/--driver."""


class DriverClient:
    def __init__(self, session: zenoh.Session, keys: Keys, driver: str, *, sender: str,
                 reply_timeout: float = 10.0, heartbeat_s: float = 1.0) -> None:
        self.session = session
        self.driver = driver
        self.command_key = keys.robot_command(driver)
        self.heartbeat_key = keys.robot_heartbeat(driver)
        self.stop_key = keys.robot_stop(driver)
        self.sender = sender
        self.reply_timeout = reply_timeout
        self.heartbeat_s = heartbeat_s
        self._seq = itertools.count(1)  # shared by the main and heartbeat threads: next() is atomic
        self.last_status: DriverStatus | None = None
        self.last_heartbeat_ok = time.monotonic()
        self.heartbeat_failures = 0
        self._closed = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None

    def _ask(self, key: str, message, reply_type, timeout: float):
        payload, attachment = message.replace(sender=self.sender, seq=next(self._seq)).encode()
        replies = request(self.session, key, payload, attachment, timeout=timeout)
        if not replies:
            raise DriverGone(f"no driver serves {key} (not started, killed, or another --run / --driver?)")
        good = [r for r in replies if r.ok]
        if not good:
            errors = "; ".join(r.error or "" for r in replies)
            # zenoh may report one timeout per route the query took: "Timeout; Timeout" is no answer too
            if all((r.error or "").strip().lower() == "timeout" for r in replies):
                raise DriverFault(f"the driver did not answer within {timeout:g} s ({key})")
            raise DriverFault(f"the driver refused the request: {errors}")
        try:
            return reply_type.decode(good[0].payload, good[0].attachment)
        except WireError as error:
            raise DriverFault(f"the driver's reply is malformed: {error}") from None

    def status(self, timeout: float | None = None) -> DriverStatus:
        status = self._ask(self.heartbeat_key, Heartbeat(sent_at=time.time()), DriverStatus,
                           timeout or self.reply_timeout)
        self.last_status = status
        self.last_heartbeat_ok = time.monotonic()
        return status

    def wait_for_driver(self, timeout: float) -> DriverStatus:
        """The driver's status once it answers, retried until `timeout` seconds pass."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.status(timeout=min(self.reply_timeout, max(0.5, deadline - time.monotonic())))
            except DriverFault:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)

    def start_trial(self, trial: int, object: int | None, start: tuple[int, int], timeout: float) -> TrialReady:
        """Ask for a trial; waits up to `timeout` for the driver's answer (an operator may be placing
        the object). A driver that is not there yet is asked again until then."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                ready = self._ask(self.command_key, TrialStart(trial=trial, object=object, start=start), TrialReady,
                                  max(0.5, deadline - time.monotonic()))
                break
            except DriverGone:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)
        if ready.trial != trial:
            raise DriverFault(f"the driver answered the start of trial {ready.trial}, not {trial}")
        if ready.status != "ok":
            raise DriverFault(f"the driver could not start trial {trial}: {ready.message or ready.status}")
        return ready

    def move(self, trial: int, step: int, move: int) -> MoveReply:
        reply = self._ask(self.command_key, MoveCommand(trial=trial, step=step, move=move), MoveReply,
                          self.reply_timeout)
        if (reply.trial, reply.step) != (trial, step):
            raise DriverFault(f"the driver answered trial {reply.trial} step {reply.step}, not trial {trial} step {step}")
        return reply

    def emergency_stop(self, reason: str, timeout: float = 2.0) -> StopAck | None:
        """Ask the driver to halt; the acknowledgement, or None when none came in `timeout`."""
        try:
            return self._ask(self.stop_key, EmergencyStop(reason=reason), StopAck, timeout)
        except DriverFault as error:
            log.error("emergency stop not acknowledged: %s", error)
            return None

    # -- heartbeat ---------------------------------------------------------------------------
    def start_heartbeat(self) -> None:
        self._heartbeat_thread = threading.Thread(target=self._beat, name="robot:heartbeat", daemon=True)
        self._heartbeat_thread.start()

    def _beat(self) -> None:
        while not self._closed.wait(self.heartbeat_s):
            try:
                self.status(timeout=max(1.0, 2 * self.heartbeat_s))
            except DriverFault as error:
                self.heartbeat_failures += 1
                if self.heartbeat_failures == 1 or self.heartbeat_failures % 10 == 0:
                    log.warning("heartbeat: %s", error)

    def close(self) -> None:
        self._closed.set()
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(5.0)
