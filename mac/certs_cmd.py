"""`mac certs`: the bus CA and one certificate per identity, for a bus with mutual TLS and access control."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

log = logging.getLogger("mac.certs")


def certs(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write the CA, certificates and keys into "
                                      "(made with mode 0700).")],
    actors: Annotated[int | None, typer.Option("--actors", "-n", min=0,
                                               help="Actor identities to make: actor-0 .. actor-N-1 (default: as "
                                               "many as the folder has, revoked ones included, or 4).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Remake the CA and every certificate, even valid "
                                        "ones (every identity then needs its new files).")] = False,
    run: Annotated[str | None, typer.Option("--run", help="Also write acl.json: the router's access control "
                                            "for this run name (as common.wire.bus.acl_config builds it).")] = None,
    table: Annotated[bool, typer.Option("--table", help="Print every key expression with the identities and "
                                        "message kinds the access control allows on it (needs --run).")] = False,
    host: Annotated[list[str] | None, typer.Option("--host", help="Another address or DNS name the "
                                                   "router's certificate names, e.g. 10.0.0.5 (repeatable).")]
    = None,
    revoke: Annotated[list[str] | None, typer.Option("--revoke", help="Revoke an actor identity, e.g. actor-3 "
                                                     "(repeatable): its files are deleted, it is listed in "
                                                     "revoked.json and acl.json gives it no rules; restart the "
                                                     "router. Its id is never made again.")] = None,
    ca_dir: Annotated[Path | None, typer.Option(help="Folder that keeps the CA's key (0700), apart from OUT, which "
                                                "services are given. Default: OUT-ca next to OUT.")] = None,
) -> None:
    """Make (or keep) the bus CA and the router, replay, learner, operator and actor-<i> certificates.

    Valid existing files are kept, so re-running with more --actors adds only the new ones. Keys are
    EC P-256, written 0600; only the router's certificate is a TLS server's (serverAuth, names 127.0.0.1,
    localhost, router and each --host), the others are clients' only (clientAuth). A service uses its
    files through common.wire.certs.load_identity(OUT, NAME).tls; see docs/secure-bus.md.
    """
    from common.wire import bus
    from common.wire import certs as certs_lib

    if table and run is None:
        raise typer.BadParameter("--table needs --run (the key expressions are under mac/<run>/)")
    if run is not None:
        from common.runtime.runs import RunError, check_run_name

        try:
            check_run_name(run)  # before any file is written
        except RunError as exc:
            raise typer.BadParameter(str(exc)) from None
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*")} if out.is_dir() else {}
    try:
        if actors is None:
            known = certs_lib.existing_actor_ids(out)
            actors = int(known[-1]) + 1 if known else 4
        identities = certs_lib.make_certs(out, actors, run=run, force=force, hosts=host or (),
                                          ca_dir=ca_dir or certs_lib.ca_key_dir(out), revoke=revoke or (),
                                          skip_revoked=True)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    except (certs_lib.CertError, OSError) as exc:
        typer.echo(f"mac certs: {exc}", err=True)
        raise typer.Exit(1) from None
    for name in revoke or ():
        typer.echo(f"revoked {name}: no certificate in {out}, no access rules"
                   + (" in acl.json; restart the router to apply them" if run else
                      "; give --run to rewrite acl.json, then restart the router"))
    written = sorted(p.name for p in out.glob("*") if before.get(p.name) != p.stat().st_mtime_ns)
    log.info("identities in %s: %s", out, ", ".join(identities))
    if table:
        ids = [i.removeprefix("actor-") for i in identities if i.startswith("actor-")]
        for key, ident, flow, messages in bus.acl_table(run, ids):
            typer.echo(f"{key:40} {ident:10} {flow:8} {', '.join(messages)}")
    kept = len(identities) + 1 - len({n.rsplit(".", 1)[0] for n in written if n.endswith(".pem")})
    typer.echo(f"{out}: {len(identities)} identities and the CA; wrote {len(written)} file(s), kept {kept} "
               f"certificate(s){'; acl.json for run ' + run if run else ''}")
