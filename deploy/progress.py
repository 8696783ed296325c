"""The progress line of `tandem train`: how far the run is, from the services' own metrics.

Between "all N services started" and the stop, the launcher shows one line: time elapsed (and
left, with --duration), env steps/s summed over the actors, the weight versions the learners
published (as their live weights sources' own sessions confirmed them, never as a metrics message
claims), success rate and episode length over the actors' last 100 episodes, and the
buffer's fill. It reads the same metrics stream as `tandem metrics`, through a client session
of its own to the router the launcher started (`services.metrics.watcher.MetricsWatcher`, without
the liveliness watch: freshness decides who counts, which is all one line needs).

On a terminal the line is redrawn in place (rich's live display, refreshed by the launcher's
watch loop, no thread of its own) and the launcher's messages print above it. Elsewhere (a
log file, a pipe) a plain line is printed every `LOG_INTERVAL_S` seconds. Both are cheap: one
summary of the latest messages per redraw.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any, TextIO

from services.metrics.tables import fmt

log = logging.getLogger("tandem.train")

REFRESH_S = 1.0  # a terminal's line is redrawn this often
LOG_INTERVAL_S = 60.0  # a plain line this often when the output is not a terminal
FIRST_LINE_S = 15.0  # the first plain line comes sooner: it shows the metrics are flowing


def clock(seconds: float) -> str:
    """h:mm:ss."""
    seconds = max(0, int(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def progress_line(summary: dict[str, Any] | None, elapsed: float, duration: float | None) -> str:
    """One line from a `services.metrics.summary.summarize` result ('-' for what is not known yet)."""
    when = f"{clock(elapsed)} elapsed"
    when += f", {clock(duration - elapsed)} left" if duration else " (Ctrl-C stops)"
    if summary is None:
        return f"{when} | waiting for the services' metrics"
    actors, buffer, versions = summary["actors"], summary["buffer"], summary["versions"]
    weights = ", ".join(f"{kind} v{fmt(versions.get(kind, {}).get('published'), 'int')}"
                        for kind in ("explorer", "discriminator"))
    fill = "buffer -" if buffer.get("fill") is None else f"buffer {fmt(buffer['fill'], 'pct')} full"
    return (f"{when} | {fmt(actors.get('steps_per_s'), 'rate')} env steps/s | {weights} | "
            f"success {fmt(actors.get('success_rate'), 'pct')}, episode length "
            f"{fmt(actors.get('episode_length'), 'rate')} (last 100) | {fill}")


class Progress:
    """The progress line of one launcher; `update()` from its watch loop, `close()` before the
    router stops (the session must close while its router still answers)."""

    def __init__(self, transport: Any, out: TextIO, duration: float | None, *,
                 interactive: bool | None = None, log_interval: float = LOG_INTERVAL_S,
                 first_line: float = FIRST_LINE_S) -> None:
        self.transport = transport
        self.out = out
        self.duration = duration
        self.interactive = _isatty(out) if interactive is None else interactive
        self.log_interval = log_interval
        self.started = time.monotonic()
        self._next = self.started + (REFRESH_S if self.interactive else min(first_line, log_interval))
        self._next_log = self._next  # launcher.log gets a line as often as a non-terminal would
        self._stack = contextlib.ExitStack()
        self.watcher: Any = None
        self._live: Any = None

    def open(self, wait: float = 10.0) -> None:
        """Connect to the router and start listening; raises if the router cannot be reached."""
        # zenoh: imported when the router is watched, so that importing this module does not load it.
        from common.transport.session import open_client
        from common.transport.keys import Keys
        from services.metrics.watcher import MetricsWatcher

        try:
            session = self._stack.enter_context(open_client(self.transport, wait=wait))
            self.watcher = self._stack.enter_context(
                MetricsWatcher(session, Keys(self.transport.run), watch_alive=False,
                               pin_sources=getattr(self.transport, "pin_sources", True)))
        except BaseException:
            self._stack.close()
            raise
        if self.interactive:
            from rich.console import Console
            from rich.live import Live
            from rich.text import Text

            console = Console(file=self.out, highlight=False)
            # Redrawn by update() only: no refresh thread, and the launcher prints through
            # print_above() instead of having its streams redirected.
            self._live = Live(Text(self.line()), console=console, auto_refresh=False, transient=False,
                              redirect_stdout=False, redirect_stderr=False)
            self._live.start()

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        summary = self.watcher.summary() if self.watcher is not None and self.watcher.messages else None
        return progress_line(summary, now - self.started, self.duration)

    def update(self, now: float | None = None) -> None:
        """Redraw (terminal) or print (elsewhere) the line when it is due."""
        now = time.monotonic() if now is None else now
        if self.watcher is None or now < self._next:
            return
        self._next = now + (REFRESH_S if self.interactive else self.log_interval)
        text = self.line(now)
        if self._live is not None:
            from rich.text import Text

            self._live.update(Text(text), refresh=True)
        else:
            print(f"tandem train: {text}", file=self.out, flush=True)
        if now >= self._next_log:
            self._next_log = now + self.log_interval
            log.info("progress: %s", text)

    def print_above(self, text: str) -> bool:
        """Print `text` above the live line; False when there is none (print it yourself)."""
        if self._live is None:
            return False
        self._live.console.print(text, markup=False, highlight=False, soft_wrap=True)
        return True

    def close(self) -> None:
        if self._live is not None:
            with contextlib.suppress(Exception):
                self._live.stop()
            self._live = None
        self.watcher = None
        self._stack.close()


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
