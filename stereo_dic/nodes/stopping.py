"""How a node process (or the graph's runner) stops on Ctrl-C, SIGTERM or SIGHUP: cleanly, once.

Light on purpose (signal and threading only): a process installs it before its heavy imports
(rclpy, numba), so a signal that comes while it starts is a quiet exit, not a traceback.
"""
from __future__ import annotations

import signal
import threading

STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP")
SPIN_POLL_S = 0.1  # how often a spinning process looks at its stop request


class StopRequest:
    """Ctrl-C, SIGTERM or SIGHUP ask this process to stop, cleanly and once.

    rclpy's own signal handler is not used (``rclpy.init(signal_handler_options=NO)``): it
    turns the signal into a KeyboardInterrupt wherever the main thread happens to be, a second
    signal (the runner's, after the terminal's) into a traceback in the middle of clean-up.
    Here a signal only sets ``event``; ``spin`` returns within ``SPIN_POLL_S`` and the caller
    destroys its nodes (a recorder closes its files). While the process is still starting (the
    kernels' warm-up can take seconds), the first signal aborts the start instead, as a
    KeyboardInterrupt the caller catches. Handlers are installed explicitly, so a process
    started with SIGINT ignored (a non-interactive shell's background job) stops on it too.
    """

    # rclpy is imported only by ``spin``: the rest runs before rclpy is loaded

    def __init__(self) -> None:
        self.event = threading.Event()
        self._starting = True
        if threading.current_thread() is threading.main_thread():
            for name in STOP_SIGNALS:
                signal.signal(getattr(signal, name), self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        first = not self.event.is_set()
        self.event.set()
        if first and self._starting:
            raise KeyboardInterrupt  # a start-up in progress is abandoned at once

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    def spin(self, executor) -> None:
        """Spin ``executor`` until a stop is requested or its context is shut down."""
        from rclpy.executors import ExternalShutdownException
        self._starting = False
        try:
            while not self.requested and executor.context.ok():
                executor.spin_once(timeout_sec=SPIN_POLL_S)
        except ExternalShutdownException:
            pass  # the context was shut down from elsewhere: a stop as well

    def stopping(self) -> None:
        """From here on (clean-up) signals only confirm the stop."""
        self._starting = False
