"""Nothing raised in a callback may take a node down: one guard for both nodes.

Input the conversions reject (`MessageRejected`) is counted under its reason (`rejected_*`) and warned
about; anything else (disk full, a closed viewer, a bug) is counted as `<what>_errors` and logged as an
error; both throttled, and the node goes on serving (docs/reliability.md)."""
from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from preflow_ros.interface.conversions import MessageRejected


class CallbackGuard:
    """`guard(what, call)` runs `call()` and returns its result, or None when it raised. `counts()` gives
    the node's counters (or None while it has none, e.g. an unconfigured lifecycle node)."""

    def __init__(self, logger, counts: Callable[[], Counter | None]):
        self.logger, self.counts = logger, counts

    def __call__(self, what: str, call):
        try:
            return call()
        except MessageRejected as e:
            self.reject(what, e)
        except Exception as e:  # noqa: BLE001 - counted, logged, and the node goes on
            self.count(f"{what}_errors")
            self.logger.error(f"{what} failed: {e}", throttle_duration_sec=5.0)
        return None

    def reject(self, what: str, e: MessageRejected) -> None:
        self.count(e.counter)
        self.logger.warn(f"ignored {what}: {e}", throttle_duration_sec=1.0)

    def count(self, key: str) -> None:
        counts = self.counts()
        if counts is not None:
            counts[key] += 1
