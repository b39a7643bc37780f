"""The policy node's control loop with an observation spec, without ROS: when to tick, when to decide, what runs.

With a spec (preflow_ros/interface/observation_spec.py) the node does not decide once per incoming message: its
sources arrive at their own rates (joint_states at sensor rate, poses at camera rate), so it samples the newest
complete observation on its own control clock, one tick per control period, and decides only when the running
chunk needs a successor: when its points left at the tick are at most the request lead (0, or d for
`replace`/`rtc`), the request rule of trainer/execution.py that the sim bridge follows in real time. A healthy
stream therefore gives one decision per chunk whatever its message rate.

- `ControlClock`: ticks on a grid of the node's clock (sim time under `use_sim_time`). The grid starts at the
  first complete observation (at its newest stamp, or the clock if later: a node whose sim clock has not been
  heard yet still answers the state it has), then every period; grid points the node could not serve in time
  are skipped, never served late; a clock that went back (a restarted simulator) starts a new grid.
- `ControlLoop.tick`: at a due tick, a decision if one is needed and the observation allows it (every source
  heard, none older than `max_observation_age`, none from before the episode's start), then the action
  scheduled at the tick (trainer/execution.py's rule over what the node sent last), which the command adapter
  turns into that tick's command. A needed decision the observation does not allow is counted by reason
  (`incomplete_ticks`, `stale_ticks`, `before_episode_ticks`) and not made: the running chunk runs out, the
  adapter holds, and the watchdog (armed by each decision) sends its hold after its timeout.
- A tick that must decide first waits, up to `wait_ns` of steady time, for every stamped source to reach the
  tick (a reading stamped at or after it): a simulator publishes the state at t and then its clock at t, and the
  two arrive in either order, so without the wait a decision could take the state of the tick before. On a
  robot it costs at most `wait_ns` per decision where a source lags the clock (a camera's capture stamps).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from preflow_ros.interface import conversions
from preflow_ros.interface.observation_spec import ObservationUnavailable
from trainer.execution import TimedChunk


class ControlClock:
    def __init__(self):
        self.last_ns: int | None = None   # the last tick

    def restart(self) -> None:
        self.last_ns = None

    def due(self, now_ns: int, period_ns: int, anchor_ns: int | None) -> int | None:
        """The time of the tick due at `now_ns`, or None. `anchor_ns`: where a new grid starts (None: not yet)."""
        if self.last_ns is None or now_ns < self.last_ns - period_ns:
            if anchor_ns is None:
                return None
            self.last_ns = anchor_ns
            return anchor_ns
        next_ns = self.last_ns + period_ns
        if now_ns < next_ns:
            return None
        self.last_ns = next_ns + (now_ns - next_ns) // period_ns * period_ns  # the latest grid point not after now
        return self.last_ns


@dataclass
class Tick:
    stamp_ns: int
    action: np.ndarray | None                   # what runs at this tick; None: nothing covers it
    answer: object = None                       # policy_runtime.Answer of a decision made at this tick
    observation: np.ndarray | None = None       # the observation it decided on
    unavailable: ObservationUnavailable | None = None   # why a needed decision was not made
    rejected: conversions.MessageRejected | None = None  # a decision the runtime refused (out of range, non-finite)


class ControlLoop:
    def __init__(self, runtime, assembler):
        self.runtime, self.assembler = runtime, assembler
        self.clock = ControlClock()
        self.running: TimedChunk | None = None   # the last decision's chunk (a hold is none)
        self.waiting: tuple[int, int] | None = None  # (tick, steady ns since) of a decision tick awaiting its state

    def restart(self) -> None:
        """Activation, reset: no chunk running, a new grid at the next observation."""
        self.clock.restart()
        self.running = self.waiting = None

    def forget_chunk(self) -> None:
        """After a hold: the next tick may decide at once."""
        self.running = None

    def lead(self) -> int:
        return self.runtime.request_lead()

    def needs_decision(self, t_ns: int) -> bool:
        return self.running is None or self.running.points_left(t_ns) <= self.lead()

    def anchor(self) -> int | None:
        """Where a grid starts: the newest stamp of a complete observation (None while one is incomplete)."""
        readings = self.assembler.readings
        if len(readings) < len(self.assembler.entries_of):
            return None
        return max(r.stamp_ns for r in readings.values())

    def caught_up(self, t_ns: int) -> bool:
        """Every stamped source has a reading of the tick's time or later (a Float64MultiArray, aged by its
        arrival, never counts against this)."""
        kinds = self.assembler.spec.sources
        return all(r.stamp_ns >= t_ns for topic, r in self.assembler.readings.items()
                   if kinds[topic] != "Float64MultiArray")

    def due(self, now_ns: int, steady_ns: int, wait_ns: int, deciding: bool) -> tuple[int, bool] | None:
        """(the tick to serve now, whether it decides), or None: no tick due, or a decision tick still waiting."""
        if self.waiting is None:
            anchor = self.anchor()
            t = self.clock.due(now_ns, self.runtime.dt_ns, None if anchor is None else max(anchor, now_ns))
            if t is None:
                return None
            if not (deciding and self.needs_decision(t)):
                return t, False
            self.waiting = (t, steady_ns)
        t, since = self.waiting
        if not self.caught_up(t) and steady_ns - since < wait_ns:
            return None
        self.waiting = None
        return t, deciding

    def tick(self, now_ns: int, steady_ns: int, max_age_ns: int, wait_ns: int, deciding: bool) -> Tick | None:
        """The tick due now, if any: its decision (when needed and possible) and the action it runs."""
        due = self.due(now_ns, steady_ns, wait_ns, deciding)
        if due is None:
            return None
        t, decides = due
        tick = Tick(t, None)
        if decides:
            self.decide(tick, now_ns, max_age_ns)
        sent = self.runtime.sent
        k = None if sent is None else sent.index_at(t)
        tick.action = None if k is None else sent.actions[k]
        return tick

    def decide(self, tick: Tick, now_ns: int, max_age_ns: int) -> None:
        rt = self.runtime
        try:
            _, obs = self.assembler.assemble(now_ns, max_age_ns, (rt.episode or {}).get("stamp_ns"))
            rt.check_observation(obs)
            tick.answer, tick.observation = rt.decide(tick.stamp_ns, obs), obs
        except ObservationUnavailable as e:
            rt.counts[e.counter] += 1
            tick.unavailable = e
            return
        except conversions.MessageRejected as e:
            tick.rejected = e
            return
        self.running = rt.sent
