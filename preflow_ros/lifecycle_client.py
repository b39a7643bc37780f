"""Drive a lifecycle node from Python, as a supervisor does (`ros2 lifecycle` is not installable from PyPI).

    python -m preflow_ros.lifecycle_client get                      # the policy node's state
    python -m preflow_ros.lifecycle_client deactivate cleanup       # transitions in order, each checked
    python -m preflow_ros.lifecycle_client --node /robot1/policy_node configure activate

The same calls from your own code: `LifecycleClient(node).change("configure")` with any rclpy node you
spin; the services are the standard `<node>/change_state` and `<node>/get_state` (lifecycle_msgs).
"""
from __future__ import annotations

import argparse
import sys

from trainer.errors import ConfigError

# Transition ids of lifecycle_msgs/msg/Transition; shutdown depends on the state it leaves.
TRANSITIONS = {"configure": 1, "cleanup": 2, "activate": 3, "deactivate": 4}
SHUTDOWN_FROM = {"unconfigured": 5, "inactive": 6, "active": 7}


def transition_id(name: str, current: str) -> int:
    if name == "shutdown":
        if current not in SHUTDOWN_FROM:
            raise ConfigError(f"no shutdown transition from {current!r}")
        return SHUTDOWN_FROM[current]
    if name not in TRANSITIONS:
        raise ConfigError(f"unknown transition {name!r}; one of {[*TRANSITIONS, 'shutdown']}")
    return TRANSITIONS[name]


class LifecycleClient:
    """`get()` -> state label; `change(name)` -> True when the node accepted and completed the transition."""

    def __init__(self, node, target: str = "/policy_node", timeout: float = 30.0):
        from lifecycle_msgs.srv import ChangeState, GetState

        self.node, self.timeout = node, timeout
        self.get_client = node.create_client(GetState, f"{target}/get_state")
        self.change_client = node.create_client(ChangeState, f"{target}/change_state")

    def _call(self, client, request):
        import rclpy

        if not client.wait_for_service(timeout_sec=self.timeout):
            raise TimeoutError(f"{client.srv_name} is not available")
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=self.timeout)
        if not future.done():
            raise TimeoutError(f"{client.srv_name} did not answer")
        return future.result()

    def get(self) -> str:
        from lifecycle_msgs.srv import GetState

        return self._call(self.get_client, GetState.Request()).current_state.label

    def change(self, name: str) -> bool:
        from lifecycle_msgs.srv import ChangeState

        request = ChangeState.Request()
        request.transition.id = transition_id(name, self.get())
        return bool(self._call(self.change_client, request).success)


def main(argv: list[str] | None = None) -> int:
    import rclpy

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("transitions", nargs="*", help="configure, activate, deactivate, cleanup, shutdown; "
                                                      "or `get`")
    parser.add_argument("--node", default="/policy_node", help="the lifecycle node's full name")
    parser.add_argument("--timeout", type=float, default=30.0)
    args = parser.parse_args(argv)
    rclpy.init()
    node = rclpy.create_node("preflow_lifecycle_client")
    try:
        client = LifecycleClient(node, args.node, args.timeout)
        for name in args.transitions or ["get"]:
            if name != "get" and not client.change(name):
                print(f"{args.node}: {name} failed (state {client.get()}; the node's log says why)", file=sys.stderr)
                return 1
            print(f"{args.node}: {client.get()}")
    except (TimeoutError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
