"""The policy node's health as one diagnostic status per concern, by the rules of docs/ros.md#diagnostics.

Pure: the node hands in its counters and state, this returns (name, level, message, values) rows that
`conversions.diagnostics_array` turns into a diagnostic_msgs/DiagnosticArray. Levels judge what happened
since the previous report (a counter that moved), so one bad message turns a status WARN for one period,
not for ever; the totals stay in the key/values.
"""
from __future__ import annotations

from dataclasses import dataclass, field

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
CONCERNS = ("decisions", "input", "limits", "recording")
# With an observation spec: control ticks that needed a decision and had no observation for it, by reason.
TICK_KEYS = ("stale_ticks", "incomplete_ticks", "before_episode_ticks")
INPUT_KEYS = ("watchdog_holds", "stale_observations", "ignored_inactive", "repeated", *TICK_KEYS)
LIMIT_KEYS = ("limited_chunks", "limited_bound_values", "limited_rate_values")
RECORDING_KEYS = ("recording_errors", "rerun_errors")


@dataclass
class Status:
    name: str
    level: int
    message: str
    values: dict


@dataclass
class NodeState:
    """What the rules look at, gathered by the node at report time."""

    lifecycle: str                   # unconfigured | inactive | active | finalized
    enabled: bool
    counts: dict                     # the runtime's counters (totals)
    latency: dict                    # LatencyStats.summary()
    control_period_ms: float
    configure_error: str = ""
    watchdog_tripped: bool = False   # a hold went out for silence and no fresh observation followed yet
    limits: dict = field(default_factory=dict)
    recording: str = ""              # the record dir, '' when not recording
    extra: dict = field(default_factory=dict)  # execution settings etc., shown with the decisions


def _concern(key: str) -> str:
    if key.startswith("rejected_") or key in INPUT_KEYS or key.endswith("_callback_errors"):
        return "input"
    if key in LIMIT_KEYS:
        return "limits"
    if key in RECORDING_KEYS:
        return "recording"
    return "decisions"


class HealthReport:
    """Keeps the counters of the previous report, so each level judges the last period only."""

    def __init__(self, node_name: str = "policy_node"):
        self.node_name = node_name
        self.previous: dict = {}

    def moved(self, counts: dict, *keys: str, prefix: str = "") -> list[str]:
        names = [k for k in counts if k in keys or (prefix and k.startswith(prefix))]
        return [k for k in names if counts[k] > self.previous.get(k, 0)]

    def statuses(self, s: NodeState) -> list[Status]:
        by_concern = {c: {} for c in CONCERNS}
        for k, v in sorted(s.counts.items()):
            by_concern[_concern(k)][k] = v
        rows = [self.decisions(s, by_concern["decisions"]), self.input(s, by_concern["input"]),
                self.limits(s, by_concern["limits"]), self.recording(s, by_concern["recording"])]
        self.previous = dict(s.counts)
        return rows

    def _status(self, concern: str, level: int, message: str, values: dict) -> Status:
        return Status(f"{self.node_name}: {concern}", level, message, values)

    def decisions(self, s: NodeState, counts: dict) -> Status:
        lat = {f"latency_{k}": v for k, v in s.latency.items()}
        values = {"state": s.lifecycle, "enabled": s.enabled, **s.extra, **lat, **counts}
        if s.lifecycle != "active" and s.configure_error:
            return self._status("decisions", ERROR, f"{s.lifecycle}: configure failed: {s.configure_error}", values)
        if s.lifecycle != "active":
            return self._status("decisions", WARN, f"not deciding: {s.lifecycle}", values)
        if not s.enabled:
            return self._status("decisions", WARN, "not deciding: disabled (hold chunks)", values)
        if bad := self.moved(s.counts, "non_finite_decisions"):
            return self._status("decisions", WARN, f"{', '.join(bad)} since the last report", values)
        p99 = s.latency.get("p99_ms")
        if p99 is not None and p99 > s.control_period_ms:
            return self._status("decisions", WARN, f"p99 latency {p99:.1f} ms above the control period "
                                                   f"{s.control_period_ms:.0f} ms", values)
        return self._status("decisions", OK, "deciding", values)

    def input(self, s: NodeState, counts: dict) -> Status:
        if s.watchdog_tripped:
            return self._status("input", ERROR, "no fresh observation: holding (watchdog)", counts)
        bad = self.moved(s.counts, "watchdog_holds", "stale_observations", "stale_ticks", prefix="rejected_")
        bad += self.moved(s.counts, *[k for k in counts if k.endswith("_callback_errors")])
        if bad:
            return self._status("input", WARN, f"{', '.join(sorted(bad))} since the last report", counts)
        return self._status("input", OK, "fresh", counts)

    def limits(self, s: NodeState, counts: dict) -> Status:
        values = {**s.limits, **counts}
        if self.moved(s.counts, "limited_chunks"):
            n = s.counts["limited_chunks"] - self.previous.get("limited_chunks", 0)
            return self._status("limits", WARN, f"{n} chunk(s) clipped since the last report", values)
        return self._status("limits", OK, "within limits", values)

    def recording(self, s: NodeState, counts: dict) -> Status:
        values = {"record_dir": s.recording, **counts}
        if bad := self.moved(s.counts, *RECORDING_KEYS):
            return self._status("recording", ERROR, f"{', '.join(bad)} since the last report", values)
        return self._status("recording", OK, f"recording to {s.recording}" if s.recording else "off", values)
