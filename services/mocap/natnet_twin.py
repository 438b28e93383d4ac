"""``python -m services.mocap.natnet_twin``: an OptiTrack stand-in streaming NatNet frames of a tip.

For trying ``python -m services.mocap --source natnet`` without the cameras: the tip stays at
``--tip-mm`` (mocap frame), with optional seeded noise, until Ctrl-C. Only loopback or this host's
own addresses make sense here.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from shared.errors import EtdeepcError
from shared.hw.natnet import COMMAND_PORT, DATA_PORT, MULTICAST_GROUP
from shared.hw.natnet_twin import NatNetTwin

log = logging.getLogger("services.mocap.natnet_twin")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (see ``--help``)."""
    parser = argparse.ArgumentParser(prog="python -m services.mocap.natnet_twin", description=__doc__.split("\n")[0])
    parser.add_argument("--version", default="4.1", help="NatNet version streamed: 3.0, 3.1, 4.0 or 4.1")
    parser.add_argument("--transport", choices=["multicast", "unicast"], default="unicast", help="how frames go out")
    parser.add_argument("--address", default="127.0.0.1", help="address the command port listens on")
    parser.add_argument("--command-port", type=int, default=COMMAND_PORT, help="command port (UDP)")
    parser.add_argument("--group", default=MULTICAST_GROUP, help="multicast group")
    parser.add_argument("--data-port", type=int, default=DATA_PORT, help="multicast data port (UDP)")
    parser.add_argument("--interface", default="127.0.0.1", help="outgoing interface address of the multicast")
    parser.add_argument("--rate-hz", type=float, default=120.0, help="frame rate, Hz")
    parser.add_argument("--rigid-body-id", type=int, default=1, help="streaming id of the tip's rigid body")
    parser.add_argument("--tip-mm", type=float, nargs=3, default=(0.0, 0.0, -90.0), metavar=("X", "Y", "Z"),
                        help="tip position streamed, mm (converted to m)")
    parser.add_argument("--noise-mm", type=float, default=0.0, help="position noise (standard deviation), mm")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Serve until SIGINT or SIGTERM."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    tip = tuple(args.tip_mm)
    try:
        with NatNetTwin(lambda: tip, version=args.version, rate_hz=args.rate_hz, rigid_body_id=args.rigid_body_id,
                        transport=args.transport, address=args.address, command_port=args.command_port,
                        group=args.group, data_port=args.data_port, interface=args.interface,
                        noise_mm=args.noise_mm, seed=args.seed) as twin:
            log.info("NatNet %s twin: command port %s:%d, %s, rigid body %d at %s mm", args.version, args.address,
                     twin.command_port, args.transport, args.rigid_body_id, tip)
            stop.wait()
            log.info("stopped after %d frames", twin.frames_sent)
    except (EtdeepcError, OSError) as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
