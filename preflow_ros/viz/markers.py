"""`policy/proposal_markers`: a decision as visualization_msgs/MarkerArray, for RViz and Foxglove.

The geometry is `decision_paths` (shared with the Rerun view): one LINE_STRIP per proposal coloured by
Q (namespace `proposals`, id k = proposal k), the critic's pick (`selected`, orange, wider) and the chunk
sent (`sent`, green). Every array starts with DELETEALL, so a smaller K leaves no stale strips behind.
The message modules are imported with this module (at the node's configure), not at its first decision.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from preflow_ros.viz import rerun_view as rv
from preflow_ros.viz.decision_paths import DecisionPaths

PROPOSAL_WIDTH_M, SELECTED_WIDTH_M, SENT_WIDTH_M = 0.002, 0.006, 0.004
NAMESPACES = ("proposals", "selected", "sent")


def _color(rgba):
    r, g, b, a = (float(c) / 255.0 for c in rgba)
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _strip(ns: str, marker_id: int, path: np.ndarray, rgba, width: float, header):
    m = Marker(header=header, ns=ns, id=marker_id, type=Marker.LINE_STRIP, action=Marker.ADD)
    m.pose.orientation.w = 1.0
    m.scale.x = width
    m.color = _color(rgba)
    m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in path]
    return m


def proposal_markers(paths: DecisionPaths, frame_id: str, stamp):
    """MarkerArray of one decision; `stamp` a builtin_interfaces/Time (the observation's)."""
    header = Header(frame_id=frame_id, stamp=stamp)
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    markers += [_strip("proposals", int(k), paths.proposals[k], paths.colors[k], PROPOSAL_WIDTH_M, header)
                for k in paths.draw_order]
    markers.append(_strip("selected", 0, paths.selected, rv.SELECTED_RGBA, SELECTED_WIDTH_M, header))
    markers.append(_strip("sent", 0, paths.sent, rv.REFINED_RGBA, SENT_WIDTH_M, header))
    return MarkerArray(markers=markers)


def paths_from_markers(msg) -> dict[str, dict[int, np.ndarray]]:
    """{namespace: {id: (n, 3) points}} of a MarkerArray (for tests and tools reading the topic back)."""
    out: dict[str, dict[int, np.ndarray]] = {}
    for m in msg.markers:
        if m.ns:
            out.setdefault(m.ns, {})[m.id] = np.array([[p.x, p.y, p.z] for p in m.points])
    return out
