"""Write config/<node>.yaml from each node's parameter table, so a description is written once, in the table.

    python scripts/write_param_files.py           # rewrite the files
    python scripts/write_param_files.py --check   # exit 1 if a file differs from its table (tests/test_ros_units.py)
"""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

from preflow_ros.interface.params import params_file

ROOT = Path(__file__).resolve().parents[1]
# node name -> the module holding its PARAMS (and, optionally, PARAM_FILE_NOTES)
TABLES = {"policy_node": "preflow_ros.policy_params", "sim_bridge": "sim_bridge.node"}


def render(node: str) -> str:
    module = importlib.import_module(TABLES[node])
    path = TABLES[node].replace(".", "/") + ".py"
    return params_file(node, path, module.PARAMS, getattr(module, "PARAM_FILE_NOTES", ()))


def main(argv: list[str]) -> int:
    stale = []
    for node in TABLES:
        path = ROOT / "config" / f"{node}.yaml"
        text = render(node)
        if "--check" in argv:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path.relative_to(ROOT)))
        else:
            path.write_text(text)
    if stale:
        print(f"out of date with their tables: {', '.join(stale)}; run python scripts/write_param_files.py",
              file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
