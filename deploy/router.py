"""`mac router` as a script (zenohd's flags), for the compose stack where the `eclipse/zenoh` image is not at hand.

`mac up` runs its own router inside the supervisor; this script is the router alone, for a run whose
services are started by hand or by another orchestrator::

    python deploy/router.py                                        # tcp/127.0.0.1:7447, loopback only
    python deploy/router.py --config deploy/zenoh/router.json5     # the compose router's settings
    python deploy/router.py --config deploy/zenoh/router.json5 --listen tcp/10.0.0.5:7447
    python deploy/router.py -c deploy/zenoh/router.json5           # zenohd's own flag: the compose router's command

Multicast scouting is always off (clients are given the router's endpoint). Runs until SIGTERM or
SIGINT, then closes the session and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

try:
    import mac  # noqa: F401
except ImportError:  # run as `python deploy/router.py` from a source tree that is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import DEFAULT_ENDPOINT  # noqa: E402  (the path fix above comes first)
from mac.router_cmd import router_config, serve_router  # noqa: E402

log = logging.getLogger("mac.router")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python deploy/router.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("-c", "--config",
                        help="Zenoh router config (JSON5), e.g. deploy/zenoh/router.json5 (-c as for zenohd).")
    parser.add_argument("--listen", action="append", default=[],
                        help=f"Endpoint to listen on (repeatable); replaces the config's. Default: {DEFAULT_ENDPOINT} "
                             "without --config.")
    parser.add_argument("--log-level", default="INFO", help="Logging level.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s router %(name)s: %(message)s")

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: stop.set())
    serve_router(router_config(args.config, args.listen), stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
