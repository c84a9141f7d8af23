"""`mac router`: a Zenoh router alone, for runs whose services are started by hand, by compose or on other hosts.

`mac up` runs its own router inside the supervisor. This is the router by itself::

    mac router                                             # tcp/127.0.0.1:7447, loopback only
    mac router --listen tcp/127.0.0.1:7500
    mac router --listen tls/0.0.0.0:7447 --certs certs     # the compose stack's router: mutual TLS as `router`,
                                                           # access rules from certs/acl.json (mac certs --run)
    mac router --listen tls/127.0.0.1:7447 --certs certs --no-acl   # mutual TLS, no access rules: on purpose only
    mac router --config zenohd.json5                       # a zenohd-style JSON5 file

With --certs the access rules are required: without acl.json (or --acl FILE) the router refuses to start
unless --no-acl says so, since any certificate of the CA could then put weights, replay flow and control.
--max-message-size bounds what a link accepts (default: the run config's [bus] max_message_size, not
Zenoh's 1 GiB; 0 leaves Zenoh's).

Multicast scouting is always off (clients are given the router's endpoint). Services are Zenoh
clients: when the router is killed and started again on the same endpoint they reconnect by
themselves and declare their subscribers, queryables and liveliness tokens again (a few seconds);
actors resend what the replay missed meanwhile. Runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from common.config import DEFAULT_ENDPOINT, BusConfig
from common.service import signal_setter
from common.wire import bus

log = logging.getLogger("mac.router")


def router_config(config_file: str | None, listen: list[str], tls: bus.TlsFiles | None = None,
                  access_control: dict | None = None,
                  max_message_size: int | None = BusConfig.max_message_size) -> zenoh.Config:
    """The router's config: `config_file` (JSON5, as zenohd reads it) or defaults, `listen` replacing its
    endpoints; `tls` and `access_control` (without a config file) lock it. `max_message_size` (default the
    run config's [bus] bound; None or 0: Zenoh's 1 GiB) bounds what a link accepts."""
    size = max_message_size or None
    if config_file is None:
        return bus.zenoh_config(mode="router", listen=listen or [DEFAULT_ENDPOINT], tls=tls,
                                access_control=access_control, max_message_size=size)
    if tls is not None or access_control is not None:
        raise ValueError("--certs and --acl go without --config (put TLS and access control in the file)")
    config = zenoh.Config.from_file(config_file)
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        raise ValueError(f"{config_file}: mode is {mode!r}, expected 'router'")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    if size is not None:
        config.insert_json5("transport/link/rx/max_message_size", json.dumps(size))
    return config


def serve_router(config: zenoh.Config, stop: threading.Event) -> None:
    endpoints = json.loads(config.get_json("listen/endpoints"))
    session = zenoh.open(config)
    log.info("zenoh router %s listening on %s (multicast scouting off)", session.zid(), endpoints)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    log.info("router stopped")


def router(
    listen: Annotated[list[str] | None, typer.Option(help=f"Endpoint to listen on (repeatable); replaces the "
                                                          f"config's. Default: {DEFAULT_ENDPOINT}.")] = None,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Zenoh router config (JSON5), e.g. "
                                                "zenohd.json5 (-c as for zenohd).")] = None,
    certs: Annotated[Path | None, typer.Option(help="Certificates from mac certs: mutual TLS as the router "
                                                    "identity (listen on tls/ endpoints).")] = None,
    acl: Annotated[Path | None, typer.Option(help="Access control (JSON), as `mac certs --run R` writes acl.json; "
                                                  "default with --certs: that folder's acl.json (required "
                                                  "unless --no-acl).")] = None,
    no_acl: Annotated[bool, typer.Option("--no-acl", help="With --certs: mutual TLS without access control, on "
                                         "purpose (every certificate of the CA may then put and read every key)."
                                         )] = False,
    max_message_size: Annotated[int, typer.Option(help="Bytes one message may have on a link (0: Zenoh's 1 GiB). "
                                                       "Default: the run config's \\[bus] max_message_size.",
                                                  min=0)] = BusConfig.max_message_size,
) -> None:
    """Run a Zenoh router alone (loopback by default) until SIGTERM or Ctrl-C."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal_setter(stop))  # never set an Event inside a handler
    try:
        tls = None
        if no_acl and acl is not None:
            raise ValueError("--acl and --no-acl exclude each other")
        if certs is not None:
            from common.wire.certs import ACL_FILE, load_identity

            tls = load_identity(certs, "router").tls
            if acl is None and not no_acl:
                acl = certs / ACL_FILE
                if not acl.is_file():
                    raise ValueError(f"{acl} is missing: with --certs the router needs its access rules (make them "
                                     f"with `mac certs --out {certs} --run RUN`, or give --acl FILE); --no-acl runs "
                                     "mutual TLS without access control, on purpose only")
            if no_acl:
                log.warning("mutual TLS WITHOUT access control (--no-acl): every certificate of the CA may put and "
                            "read every key, weights and control included")
        rules = json.loads(acl.read_text()) if acl is not None else None
        cfg = router_config(str(config) if config else None, list(listen or []), tls, rules, max_message_size)
    except (ValueError, OSError, RuntimeError, zenoh.ZError) as exc:
        raise typer.BadParameter(str(exc)) from None
    serve_router(cfg, stop)
