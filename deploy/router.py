"""A standalone Zenoh router for MAC services on other hosts, where the `eclipse/zenoh` image is not at hand.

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
import json
import logging
import signal
import sys
import threading
from pathlib import Path

try:
    from common import bus
except ImportError:  # run as `python deploy/router.py` from a source tree that is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from common import bus

import zenoh

from common.config import DEFAULT_ENDPOINT

log = logging.getLogger("mac.router")


def router_config(config_file: str | None, listen: list[str]) -> zenoh.Config:
    """The router's config: `config_file` (JSON5, as zenohd reads it) or defaults, `listen` replacing its endpoints."""
    if config_file is None:
        return bus.zenoh_config(mode="router", listen=listen or [DEFAULT_ENDPOINT])
    config = zenoh.Config.from_file(config_file)
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        raise ValueError(f"{config_file}: mode is {mode!r}, expected 'router'")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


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
    config = router_config(args.config, args.listen)
    endpoints = json.loads(config.get_json("listen/endpoints"))
    session = zenoh.open(config)
    log.info("zenoh router %s listening on %s (multicast scouting off)", session.zid(), endpoints)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
