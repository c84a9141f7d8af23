"""A linear cost model fitted to the capacity bench's steps, and its projection to more actors (pure: no I/O).

    model = fit_model(transitions_steps, weights_steps, constants)
    projection = project(model, (64, 256, 1024))       # {"64": {...}, "256": {...}, "1024": {...}}
    projection["1024"]["bottleneck"]                    # the resource that gives first

What one actor costs: `steps_per_s / publish_batch` transition messages a second of `message_bytes` each, and one
copy of every weights broadcast (`weights_bytes`, `broadcasts_per_s`). What a message costs: CPU seconds in the
replay (slope of its CPU over accepted messages/s across the steps) and in the router (the same slope, after
the router's weights forwarding, fitted on the weights-only steps, is taken out). Resources and their limits:
- replay CPU: 1 core (its ingest, flow and sampling run in one Python process under one GIL)
- router CPU: the machine's cores (Zenoh's Rust threads)
- weights bandwidth: the most weights bytes/s the router delivered in the bench (a lower bound on the limit when
  the weights ladder never failed)
- replay actor ids: `replay.max_actors` (rows from more actor ids are refused)
A resource's utilisation is demand / limit; the bottleneck is the resource with the highest utilisation, and
`actors_at_limit` is where its demand line crosses its limit. `bottleneck_limit_kind` says how that limit is
known: a "lower bound" (a ladder that never failed) can make a resource look like the bottleneck too early.
"""

from __future__ import annotations

import math


def fit_line(xs: list[float], ys: list[float]) -> dict:
    """Least squares y = intercept + slope * x with both kept >= 0 (costs are not negative); one point (or no
    spread in x) fits through the origin."""
    pts = [(float(x), float(y)) for x, y in zip(xs, ys, strict=True) if x is not None and y is not None]
    if not pts:
        return {"intercept": 0.0, "slope": 0.0, "points": 0}
    n = len(pts)
    mx = sum(x for x, _ in pts) / n
    my = sum(y for _, y in pts) / n
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    if n < 2 or sxx <= 1e-12 * max(1.0, mx * mx):
        slope = my / mx if mx > 0 else 0.0
        return {"intercept": 0.0, "slope": max(0.0, slope), "points": n}
    slope = sum((x - mx) * (y - my) for x, y in pts) / sxx
    intercept = my - slope * mx
    if slope < 0:  # no measurable growth: the cost is flat
        slope, intercept = 0.0, my
    elif intercept < 0:  # through the origin instead
        slope, intercept = sum(x * y for x, y in pts) / sum(x * x for x, _ in pts), 0.0
    return {"intercept": intercept, "slope": slope, "points": n}


def fit_model(transitions_steps: list[dict], weights_steps: list[dict], constants: dict) -> dict:
    """The per-actor, per-message and per-broadcast figures from the steps (field names as
    `benchmarks.capacity` writes them) and `constants` (steps_per_s, publish_batch, message_bytes,
    weights_bytes, broadcasts_per_s, cores, max_actors, weights_ceiling_bytes_per_s, weights_ceiling_kind)."""
    c = constants
    msgs_per_actor = c["steps_per_s"] / c["publish_batch"]
    router_weights = fit_line([s["weights_bytes_per_s"] for s in weights_steps],
                              [s["router_cpu"] for s in weights_steps])
    replay = fit_line([s["messages_per_s"] for s in transitions_steps], [s["replay_cpu"] for s in transitions_steps])
    # the router's CPU in the transitions steps, less what forwarding weights to those actors cost
    router_rest = [s["router_cpu"] - router_weights["slope"] * s["weights_bytes_per_s"] for s in transitions_steps]
    router = fit_line([s["messages_per_s"] for s in transitions_steps], router_rest)
    return {
        "per_actor": {"messages_per_s": msgs_per_actor, "bytes_per_s": msgs_per_actor * c["message_bytes"],
                      "rows_per_s": c["steps_per_s"],
                      "weights_bytes_per_s": c["weights_bytes"] * c["broadcasts_per_s"]},
        "per_broadcast": {"bytes": c["weights_bytes"], "broadcasts_per_s": c["broadcasts_per_s"],
                          "router_cpu_s_per_byte": router_weights["slope"]},
        "per_message": {"bytes": c["message_bytes"], "replay_cpu_s": replay["slope"], "router_cpu_s": router["slope"]},
        "fits": {"replay_cpu_vs_messages_per_s": replay, "router_cpu_vs_messages_per_s": router,
                 "router_cpu_vs_weights_bytes_per_s": router_weights},
        "limits": {"replay_cpu": 1.0, "router_cpu": float(c["cores"]),
                   "weights_bandwidth": float(c["weights_ceiling_bytes_per_s"]),
                   "replay_actor_ids": float(c["max_actors"])},
        "weights_bandwidth_limit_kind": c["weights_ceiling_kind"],
        # how each limit is known: a limit only known as a lower bound may not be where that resource gives
        "limit_kinds": {"replay_cpu": "assumed (one GIL)", "router_cpu": "the machine's cores",
                        "weights_bandwidth": c["weights_ceiling_kind"], "replay_actor_ids": "configured"},
    }


def _demand(model: dict, n: float) -> dict[str, float]:
    per, f = model["per_actor"], model["fits"]
    msgs = n * per["messages_per_s"]
    wbytes = n * per["weights_bytes_per_s"]
    replay, router = f["replay_cpu_vs_messages_per_s"], f["router_cpu_vs_messages_per_s"]
    return {
        "replay_cpu": replay["intercept"] + replay["slope"] * msgs,
        "router_cpu": (router["intercept"] + router["slope"] * msgs
                       + f["router_cpu_vs_weights_bytes_per_s"]["slope"] * wbytes),
        "weights_bandwidth": wbytes,
        "replay_actor_ids": n,
    }


def actors_at_limit(model: dict, resource: str) -> float | None:
    """Where the resource's (linear) demand reaches its limit; None when it never does (no growth)."""
    d0, d1 = _demand(model, 0.0)[resource], _demand(model, 1.0)[resource]
    limit = model["limits"][resource]
    if limit <= 0:
        return 0.0
    slope = d1 - d0
    if slope <= 0:
        return None if d0 < limit else 0.0
    return max(0.0, (limit - d0) / slope)


def project(model: dict, actors: tuple[int, ...] = (64, 256, 1024)) -> dict:
    """Demand, utilisation and the bottleneck at each actor count (keys: the counts as strings)."""
    out = {}
    for n in actors:
        demand = _demand(model, float(n))
        util = {k: (v / model["limits"][k] if model["limits"][k] > 0 else math.inf) for k, v in demand.items()}
        per = model["per_actor"]
        out[str(n)] = {
            "actors": n,
            "rows_per_s": n * per["rows_per_s"],
            "messages_per_s": n * per["messages_per_s"],
            "transitions_bytes_per_s": n * per["bytes_per_s"],
            "demand": demand,
            "utilisation": util,
            "bottleneck": max(util, key=util.get),
            "bottleneck_limit_kind": model["limit_kinds"][max(util, key=util.get)],
            "fits": all(u <= 1.0 for u in util.values()),
        }
    return out


def capacity_estimate(model: dict) -> dict:
    """Actors at each resource's limit and the smallest of them (what the model says one replay, one router
    and one learner carry)."""
    at = {k: actors_at_limit(model, k) for k in model["limits"]}
    finite = {k: v for k, v in at.items() if v is not None}
    first = min(finite, key=finite.get) if finite else None
    return {"actors_at_limit": at, "first_limit": first, "actors": finite[first] if first else None}
