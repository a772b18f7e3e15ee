"""`advla-policy-server`: LeRobot's own async inference server (gRPC), with ADVLA registered and allowed.

LeRobot 0.6.1's `lerobot.async_inference.policy_server` serves only the policy types hard-coded in
`async_inference/constants.py::SUPPORTED_POLICIES`, and its entry point never loads plugins. This entry point
imports the plugin (registers `advla`), adds `advla` to that list in place (the server module holds the same
list object) and runs LeRobot's `serve()` with the same flags:

    advla-policy-server --host=127.0.0.1 --port=8080 --fps=10
    # on the robot side, LeRobot's stock client:
    python -m lerobot.async_inference.robot_client --policy_type=advla \\
        --pretrained_name_or_path=<checkpoint>/pretrained_model --robot.type=... --actions_per_chunk=10 ...

Needs LeRobot's `async` extra: `pip install 'lerobot_policy_advla[async]'` (grpcio).
"""

from __future__ import annotations

import sys


def allow_advla() -> None:
    """Register the plugin and add `advla` to LeRobot's server allow-list (idempotent)."""
    import lerobot_policy_advla  # noqa: F401  (registers --policy.type=advla; the server loads no plugins)
    from lerobot.async_inference import constants

    if "advla" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("advla")


def main(argv: list[str] | None = None) -> int:
    try:
        import grpc  # noqa: F401
    except ImportError:
        print("advla-policy-server needs LeRobot's async extra (grpcio): expected `import grpc` to work, it "
              "failed. Install it with `pip install 'lerobot_policy_advla[async]'` (or `uv sync`, whose dev "
              "group has it).", file=sys.stderr)
        return 2
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # other plugins too (robots, cameras), as every lerobot-* CLI does
    allow_advla()
    from lerobot.async_inference.policy_server import serve

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    serve()  # draccus parses sys.argv: --host, --port, --fps, --inference_latency, --obs_queue_timeout
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
