"""``softtwin ros2``: the ROS 2 bridge (one robot namespace on the ROS graph).

::

    softtwin ros2 --sim                                   # the digital twin, namespace "peter"
    softtwin ros2 --serial /dev/ttyACM0 --namespace peter_lab
    softtwin ros2 --server http://127.0.0.1:8080/?token=T # a client of `softtwin serve`

Needs the ``ros2`` extra (``pip install 'softtwin[ros2]'`` then
``python -m softtwin.ros2.msgbuild`` for ``tf2_msgs``); rclpy is imported only when the command
runs, so ``softtwin --help`` works without it. See docs/guide-ros2.md.
"""

from __future__ import annotations

import argparse
import logging
import sys

__all__ = ["register", "run", "main"]

log = logging.getLogger("softtwin.ros2")

INSTALL_HINT = (
    "install the ROS 2 extra: pip install -e '.[ros2]' && python -m softtwin.ros2.msgbuild (docs/guide-ros2.md)"
)


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``ros2`` subcommand to ``softtwin``'s subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    from softtwin.estimation.observers import DEFAULT_OBSERVER, OBSERVERS

    p = subparsers.add_parser(
        "ros2",
        help="ROS 2 bridge: publish the robot (joint states, TF, sensors, markers), take targets and e-stops",
        description="Publish one robot namespace on ROS 2 (REP-103: m, rad, Z up): "
        "/<ns>/joint_states, /tf, /<ns>/tip_pose, /<ns>/tof_i, /<ns>/imu_i, /<ns>/markers, "
        "/<ns>/move_status; subscribe /<ns>/target (geometry_msgs/PointStamped, frame_id names the "
        "platform) and /<ns>/estop (std_msgs/Empty); services /<ns>/estop, /<ns>/stop, /<ns>/reset "
        "(std_srvs/Trigger).",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--sim", action="store_true", help="run the digital twin here, behind a pseudo-terminal (the default)"
    )
    src.add_argument("--serial", metavar="PORT", help="serial port of the robot (/dev/ttyACM0, a pyserial URL)")
    src.add_argument(
        "--server", metavar="URL", help="be a client of `softtwin serve` (the URL it prints, or ws://host:port/ws)"
    )
    p.add_argument("--token", help="access token of --server (default: the URL's ?token=)")
    p.add_argument(
        "--robot",
        metavar="FILE",
        help="robot description TOML (default robots/peter.toml; with --server: the server's)",
    )
    p.add_argument(
        "--namespace",
        metavar="NS",
        help="ROS namespace of this robot (default: its name, e.g. 'peter'); one namespace per robot on a network",
    )
    p.add_argument(
        "--observer",
        default=DEFAULT_OBSERVER,
        choices=list(OBSERVERS),
        help=f"observer (default {DEFAULT_OBSERVER}; rigid = the paper's); not with --server",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=30.0,
        metavar="HZ",
        help="rate of joint states, TF, tip pose and markers (default 30 Hz)",
    )
    p.add_argument("--baud", type=int, default=115200, help="baud rate of --serial (default 115200)")
    p.add_argument(
        "--tare-s",
        type=float,
        default=0.0,
        metavar="S",
        help="IMU tare: the robot rests straight for the first S seconds (default 0: off)",
    )
    p.add_argument(
        "--tolerance-mm",
        type=float,
        default=3.0,
        metavar="MM",
        help="a move is reached within this distance (default 3 mm)",
    )
    p.add_argument(
        "--move-timeout-s",
        type=float,
        default=30.0,
        metavar="S",
        help="a move that is not reached by then stops (default 30 s)",
    )
    p.add_argument("--world-frame", metavar="FRAME", help="frame id of the robot base (default <ns>/world)")
    p.add_argument(
        "--parent-frame",
        metavar="FRAME",
        help="also publish /tf_static FRAME -> <ns>/world (e.g. 'map'; several robots in one scene)",
    )
    p.add_argument(
        "--base-xyz-m",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="where the robot base sits in --parent-frame [m] (default 0 0 0)",
    )
    p.add_argument("--sim-seed", type=int, default=0, help="seed of the twin's sensors (default 0)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(func=run)
    return p


def _make_source(args):
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.ros2.source import LocalSource, ServerSource

    tol = args.tolerance_mm * 1e-3
    if not tol > 0:
        raise ValueError(f"--tolerance-mm {args.tolerance_mm} must be > 0")
    if args.server:
        return ServerSource(args.server, args.token, tolerance_m=tol)
    if args.token:
        raise ValueError("--token goes with --server")
    robot = load_robot(args.robot or default_robot_path())
    return LocalSource(
        robot,
        args.serial,
        baud=args.baud,
        observer=args.observer,
        tare_s=args.tare_s,
        tolerance_m=tol,
        move_timeout_s=args.move_timeout_s,
        sim_seed=args.sim_seed,
    )


def run(args: argparse.Namespace) -> int:
    """Entry point of ``softtwin ros2``.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by the parser of :func:`register`.
    """
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        import rclpy
        from rclpy.executors import ExternalShutdownException
    except ImportError as exc:
        print(f"softtwin ros2: rclpy is not available ({exc}): {INSTALL_HINT}", file=sys.stderr)
        return 2
    try:
        import tf2_msgs.msg  # noqa: F401  (built by softtwin.ros2.msgbuild)
    except ImportError:
        print(
            f"softtwin ros2: tf2_msgs is not installed: run python -m softtwin.ros2.msgbuild ({INSTALL_HINT})",
            file=sys.stderr,
        )
        return 2
    from softtwin.ros2.convert import sanitize_namespace
    from softtwin.ros2.node import BridgeNode, spin

    source = _make_source(args)
    source.start()
    node = None
    rclpy.init()
    try:
        ns = sanitize_namespace(args.namespace or source.robot.name)
        node = BridgeNode(
            source,
            ns,
            rate_hz=args.rate_hz,
            world_frame=args.world_frame,
            parent_frame=args.parent_frame,
            base_xyz_m=args.base_xyz_m,
        )
        print(
            f"softtwin ros2: publishing {source.robot.name} on /{ns} "
            f"(ROS_DOMAIN_ID={__import__('os').environ.get('ROS_DOMAIN_ID', '0')})",
            flush=True,
        )
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        source.close()
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    print(
        "softtwin ros2: stopped" + (" (the server keeps the robot)" if args.server else ", valves closed"), flush=True
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.ros2_cli [options]`` (the options of ``softtwin ros2``).

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="softtwin")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["ros2", *(argv if argv is not None else sys.argv[1:])])
    try:
        return args.func(args)
    except (ValueError, OSError, ConnectionError) as exc:
        print(f"softtwin ros2: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
