#!/bin/sh
# Entry point of every MAC container (after tini): hands the service its own bus identity, then drops root.
#
#   tini -- sh deploy/entrypoint.sh COMMAND...
#
# The compose stack mounts the certificates from `mac certs` read-only at /certs-in (MAC_CERTS_IN). Their keys
# are 0600 and owned by whoever made them, so the services (user mac, uid 10001) cannot read them there. Started
# as root, this script copies what this one service needs, and nothing else, into /run/mac/certs, owned by mac:
#   MAC_IDENTITY=router|replay|learner  ca.pem, <identity>.pem, <identity>.key (and the router's acl.json)
#   MAC_IDENTITY=actor                  ca.pem and one actor's pair: actor-$ACTOR_ID when ACTOR_ID is set, else the
#                                       lowest-numbered actor-N whose lock /claims/actor-N.lock is free (a volume
#                                       shared by the actor containers). The lock is held by the actor process
#                                       for its whole life (fd 9), so two live actors never share an identity and a
#                                       restarted container takes a free one again. ACTOR_ID is exported for
#                                       actor-entrypoint.sh.
# and then runs COMMAND as mac (setpriv, with no capability left and no_new_privs: no setuid file gives root back). MAC_CERTS_DIR, MAC_CLAIMS and MAC_USER change those three places. After the drop the mounted keys are unreadable again: a service holds
# only its own key, never the CA's or the operator's. Without MAC_IDENTITY or /certs-in (a plain-TCP run) it only
# drops root. Run as another user already (compose `user:`), it copies nothing and runs COMMAND as it is.
set -eu

src=${MAC_CERTS_IN:-/certs-in}
dst=${MAC_CERTS_DIR:-/run/mac/certs}  # [bus] certs in config/mac.toml
claims=${MAC_CLAIMS:-/claims}
user=${MAC_USER:-mac}
ident=${MAC_IDENTITY:-}

die() { echo "entrypoint: $*" >&2; exit 2; }

if [ "$(id -u)" != 0 ]; then
    exec "$@"
fi
group=$(id -gn "$user") || die "no user $user here (MAC_USER)"

claim() {  # claim N: take /claims/actor-N.lock on fd 9, or fail
    exec 9>"$claims/actor-$1.lock"
    if flock -n 9; then return 0; fi
    exec 9>&-
    return 1
}

if [ -n "$ident" ] && [ -d "$src" ]; then
    [ -f "$src/ca.pem" ] || die "$src/ca.pem is missing: make the certificates with \`mac certs\` (deploy/README.md)"
    if [ "$ident" = actor ]; then
        mkdir -p "$claims"
        if [ -n "${ACTOR_ID:-}" ]; then
            [ -f "$src/actor-$ACTOR_ID.pem" ] || die "ACTOR_ID=$ACTOR_ID but $src has no actor-$ACTOR_ID.pem"
            claim "$ACTOR_ID" || die "actor-$ACTOR_ID is in use by another live actor"
        else
            ids=$(for f in "$src"/actor-*.pem; do n=${f##*/actor-}; echo "${n%.pem}"; done | grep -E '^[0-9]+$' \
                  | sort -n || true)
            [ -n "$ids" ] || die "$src holds no actor certificates: \`mac certs --actors N\` makes actor-0..N-1"
            ACTOR_ID=
            for n in $ids; do
                if claim "$n"; then ACTOR_ID=$n; break; fi
            done
            [ -n "$ACTOR_ID" ] || die "every actor certificate in $src ($(echo $ids | tr ' ' ,)) is in use by a live \
actor: make more with \`mac certs --actors N --run RUN\` and restart the router (its access rules name each actor)"
        fi
        export ACTOR_ID
        ident=actor-$ACTOR_ID
    fi
    for f in "$ident.pem" "$ident.key"; do
        [ -f "$src/$f" ] || die "$src/$f is missing (\`mac certs\` makes one pair per identity)"
    done
    install -d -m 0700 -o "$user" -g "$group" "$dst"
    install -m 0644 -o "$user" -g "$group" "$src/ca.pem" "$src/$ident.pem" "$dst/"
    install -m 0600 -o "$user" -g "$group" "$src/$ident.key" "$dst/"
    if [ "$ident" = router ]; then  # mac router --certs refuses to run without its access rules (unless --no-acl)
        if [ -f "$src/acl.json" ]; then
            install -m 0644 -o "$user" -g "$group" "$src/acl.json" "$dst/"
        elif [ "${MAC_NO_ACL:-0}" != 1 ]; then
            die "$src/acl.json is missing: make the access rules with \`mac certs --out DIR --run RUN\` (or set \
MAC_NO_ACL=1 and give mac router --no-acl: mutual TLS without access control)"
        fi
    fi
    echo "entrypoint: bus identity $ident" >&2
fi

exec setpriv --reuid="$user" --regid="$group" --init-groups --no-new-privs --inh-caps=-all -- "$@"
