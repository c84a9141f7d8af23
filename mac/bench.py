"""`mac bench`: MAC's throughput side by side with bare in-process loops and Stable-Baselines3 DDPG.

The measuring is `benchmarks.figures` (its docstring lists the figures); this command picks the budget, shows
progress, prints the table and writes bench.json and bench.png.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

from common.config import load_config

log = logging.getLogger("mac.bench")


def _print_table(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"mac bench ({r['budget']}, {r['date']})")
    t.add_column("figure")
    t.add_column("MAC", justify="right")
    t.add_column("baseline", justify="right")
    t.add_column("ratio", justify="right")
    t.add_row("actor env steps/s (service vs bare loop)", f"{r['actor_service_steps_per_s']:.0f}",
              f"{r['bare_actor_steps_per_s']:.0f}", f"{r['actor_overhead_ratio']:.2f}")
    t.add_row("learner updates/s (service vs bare loop)", f"{r['learner_service_updates_per_s']:.0f}",
              f"{r['bare_learner_updates_per_s']:.0f}", f"{r['learner_ratio']:.2f}")
    for key, size in zip(("replay_small", "replay_large"), r["replay_sizes"], strict=True):
        t.add_row(f"replay at {size:,}: inserts/s | batches of 64/s", f"{r[key]['inserts_per_s']:,.0f}",
                  f"{r[key]['sampled_batches_per_s']:,.0f}", "")
    how = "direct" if r["replay_small"].get("log_direct") else "through the page cache"
    t.add_row(f"replay ingest/s: durable log on ({how}) vs off (same size, {r['rounds']} runs each, in turns)",
              f"{r['replay_small']['inserts_per_s']:,.0f}",
              f"{r['replay_small_nolog']['inserts_per_s']:,.0f}", f"{r['durability_ratio']:.2f}")
    t.add_row(f"system env steps/s: mTLS + access control vs plain TCP ({r['secure']['actors']} actors x "
              f"{r['secure']['envs_per_actor']} envs, {r['rounds']} runs each, in turns)",
              f"{r['secure']['env_steps_per_s']:.0f}",
              f"{r['secure_plain']['env_steps_per_s']:.0f}", f"{r['security_ratio']:.2f}")
    t.add_row(f"env steps/s: MAC ({r['best_actors']} actors x {r['best_envs_per_actor']} envs) vs SB3 DDPG",
              f"{max(s['env_steps_per_s'] for s in r['scaling']):.0f}", f"{r['sb3']['env_steps_per_s']:.0f}",
              f"{r['vs_sb3_steps_ratio']:.2f}")
    lim = r["system_limit"]
    t.add_row(f"system env steps/s vs the limit of {lim['cores']} cores, pooled over the bench (env "
              f"{r['bare_parts']['env_step_ms']:.2f} + encode {r['bare_parts']['encode_ms_per_image']:.2f} + "
              f"{lim['updates_per_env_step']:.2f} updates: {lim['per_step_ms']:.2f} ms a step)",
              f"{max(s['env_steps_per_s'] for s in r['scaling']):.0f}", f"{r['system_limit_steps_per_s']:.0f}",
              f"{r['system_efficiency_pooled']:.2f}")
    near = next(s for s in r["scaling"] if [s["actors"], s["envs_per_actor"]] == r["system_efficiency_layout"])
    t.add_row(f"system efficiency: the layout closest to the limit ({near['actors']} x {near['envs_per_actor']}) vs "
              "the limit measured next to it", f"{near['env_steps_per_s']:.0f}", f"{near['limit_steps_per_s']:.0f}",
              f"{r['system_efficiency']:.2f}")
    gap = near.get("cpu_gap_ms_per_env_step")
    if gap:
        t.add_row(f"  where its cores went, ms an env step (the machine's vs the limit's bare costs): actors "
                  f"{gap['actors']:+.2f}, learner {gap['learner']:+.2f}, replay + router {gap['services']:.2f}, "
                  f"idle {gap['idle']:.2f}, other {gap['other']:+.2f} beyond the bare {gap['bare']:.2f}",
                  f"{gap['total']:.2f}", f"{gap['bare']:.2f}", f"{gap['bare'] / gap['total']:.2f}")
    for s in r["scaling"]:
        t.add_row(f"system, {s['actors']} actor(s) x {s['envs_per_actor']} env(s): steps/s | updates/s | lag mean; "
                  f"vs its limit", f"{s['env_steps_per_s']:.0f}", f"{s['updates_per_s']:.0f}",
                  f"{_f(s['policy_lag_mean'])}; {s['efficiency']:.2f}")
    Console().print(t)


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(22, 4))
    ratios = {"actor\noverhead": (r["actor_overhead_ratio"], 0.9), "learner": (r["learner_ratio"], 0.9),
              "system vs\nlimit": (r["system_efficiency"], 0.90), "vs SB3\nsteps": (r["vs_sb3_steps_ratio"], 3.0)}
    axes[0].bar(list(ratios), [v for v, _ in ratios.values()],
                color=["tab:blue", "tab:orange", "tab:olive", "tab:green"])
    axes[0].scatter(list(ratios), [g for _, g in ratios.values()], marker="_", s=600, c="k", zorder=3, label="goal")
    axes[0].legend()
    axes[0].set_title("ratios against their goals")
    n = [f"{s['actors']}x{s['envs_per_actor']}" for s in r["scaling"]]
    axes[1].plot(n, [s["env_steps_per_s"] for s in r["scaling"]], "o-", label="env steps/s")
    axes[1].plot(n, [s["updates_per_s"] for s in r["scaling"]], "s-", label="updates/s")
    axes[1].plot(n, [s["limit_steps_per_s"] for s in r["scaling"]], "_", ms=30, c="gray",
                 label="limit of the cores, measured next to each")
    axes[1].axhline(r["sb3"]["env_steps_per_s"], ls="--", c="tab:red", label="SB3 env steps/s")
    axes[1].set_xlabel("actors x envs per actor")
    axes[1].legend()
    axes[1].set_title("scaling on this machine")
    keys = ("replay_small", "replay_large")
    labels = [f"{n // 1000}k stored" for n in r["replay_sizes"]]
    axes[2].bar(labels, [r[k]["inserts_per_s"] / 1e3 for k in keys], color="tab:purple")
    axes[2].axhline(200, ls="--", c="gray", lw=1)
    axes[2].set_title("replay ingest, k transitions/s (goal 200k)")
    axes[3].bar(labels, [r[k]["sampled_batches_per_s"] for k in keys], color="tab:brown")
    axes[3].axhline(2000, ls="--", c="gray", lw=1)
    axes[3].set_title("replay sampling, batches of 64/s (goal 2000)")
    _plot_gap(axes[4], r["scaling"])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_GAP_PARTS = (("actors", "actors beyond env + encode", "tab:blue"),
              ("learner", "learner beyond its updates", "tab:orange"),
              ("services", "replay + router + supervisor", "tab:purple"),
              ("idle", "idle cores", "lightgray"),
              ("other", "other", "tab:gray"))


def _plot_gap(ax, scaling: list[dict]) -> None:
    """Each layout's ms of the machine an env step beyond the limit's bare costs, by where it went."""
    rows = [(f"{s['actors']}x{s['envs_per_actor']}", s["cpu_gap_ms_per_env_step"]) for s in scaling
            if s.get("cpu_gap_ms_per_env_step")]
    width = 0.8 / len(_GAP_PARTS)
    for k, (key, label, color) in enumerate(_GAP_PARTS):
        ax.bar([i + (k - len(_GAP_PARTS) / 2 + 0.5) * width for i in range(len(rows))], [g[key] for _, g in rows],
               width, color=color, label=label)
    ax.axhline(0, c="k", lw=0.8)
    ax.set_xticks(range(len(rows)), [name for name, _ in rows])
    ax.set_xlabel("actors x envs per actor")
    ax.legend(fontsize=7)
    ax.set_title("ms of CPU an env step beyond the bare costs")


def _print_capacity(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    how = (f"weights pulled every {r['weights_period_s']:g} s" if r.get("weights_mode") == "pull"
           else "weights pushed")
    t = Table(title=f"mac bench --capacity ({r['budget']}, {r['date']}, {r['steps_per_s_per_actor']:g} steps/s "
                    f"per actor, durable log on, {how} as {r.get('weights_dtype', 'float32')}"
                    f"{', learner at nice ' + str(r['learner_nice']) if r.get('learner_nice') else ''})")
    for col in ("actors", "rows/s offered", "accepted", "share", "put p99 ms", "replay CPU", "router CPU",
                "learner wait ms", "weights arrived"):
        t.add_column(col, justify="right")
    for s in r["transitions_steps"] + r["weights_steps"]:
        share = s["weights"]["arrived_share"]
        who = f"{s['actors']}" if s["actors"] else f"{s['subscribers']} (weights only)"
        t.add_row(who, f"{s['offered_rows_per_s']:,.0f}", f"{s['accepted_rows_per_s']:,.0f}",
                  _f(s["accepted_share"], 2),
                  _f(None if s["put_latency_p99_s"] is None else 1e3 * s["put_latency_p99_s"]),
                  _f(s["replay_cpu"], 2), _f(s["router_cpu"], 2), _f(s["learner_wait_ms_per_update"], 2),
                  _f(share, 2))
    Console().print(t)
    lower = {False: " (not reached: a lower bound)", True: ""}
    typer.echo(f"capacity, transitions: {r['capacity_actors_transitions']} actors"
               f"{lower[r['capacity_transitions_reached']]}; weights: {r['capacity_actors_weights']} subscribers"
               f"{lower[r['capacity_weights_reached']]}")
    for n, p in r["projection"].items():
        u = ", ".join(f"{k} {v:.2f}" for k, v in p["utilisation"].items())
        typer.echo(f"projected at {n} actors: utilisation {u}; bottleneck {p['bottleneck']}")
    typer.echo(f"bottleneck at 1024 actors: {r['bottleneck_at_1024']} (its limit: "
               f"{r['bottleneck_at_1024_limit_kind']})")


def _f(x, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def plot_capacity(r: dict, path: Path) -> None:
    """Rows/s per step, CPU per step with the fitted lines, weights arrivals, projected utilisation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    ts, ws = r["transitions_steps"], r["weights_steps"]
    n = [s["actors"] for s in ts]
    axes[0].plot(n, [s["offered_rows_per_s"] for s in ts], "o--", label="offered")
    axes[0].plot(n, [s["accepted_rows_per_s"] for s in ts], "s-", label="accepted by the replay")
    axes[0].set_xscale("log", base=2)
    axes[0].set_xlabel("actors")
    axes[0].set_title(f"transitions, rows/s (capacity {r['capacity_actors_transitions']})")
    axes[0].legend()
    msgs = [s["messages_per_s"] for s in ts]
    fits = r["model"]["fits"]
    for key, fit, style in (("replay_cpu", "replay_cpu_vs_messages_per_s", "o"),
                            ("router_cpu", "router_cpu_vs_messages_per_s", "s"), ("learner_cpu", None, "^")):
        line = axes[1].plot(msgs, [s[key] if s[key] is not None else float("nan") for s in ts], style,
                            label=key.replace("_", " "))
        if fit is not None and msgs:
            f = fits[fit]
            xs = [0.0, max(msgs)]
            axes[1].plot(xs, [f["intercept"] + f["slope"] * x for x in xs], "-", c=line[0].get_color(), lw=1)
    axes[1].set_xlabel("accepted messages/s")
    axes[1].set_title("CPU, cores (lines: the fitted model)")
    axes[1].legend()
    sub = [s["subscribers"] for s in ws]
    axes[2].plot(sub, [s["weights"]["arrived_share"] or 0.0 for s in ws], "o-", label="arrived in one period")
    axes[2].axhline(r["criteria"]["arrive_min"], ls=":", c="gray")
    ax2 = axes[2].twinx()
    ax2.plot(sub, [s["weights_bytes_per_s"] / 1e6 for s in ws], "s--", c="tab:red", label="MB/s delivered")
    axes[2].set_xscale("log", base=2)
    axes[2].set_xlabel("weights subscribers")
    axes[2].set_title(f"weights (capacity {r['capacity_actors_weights']})")
    axes[2].legend(loc="lower left")
    ax2.legend(loc="lower right")
    proj = r["projection"]
    resources = list(next(iter(proj.values()))["utilisation"])
    width = 0.8 / len(proj)
    for k, (label, p) in enumerate(proj.items()):
        axes[3].bar([i + k * width for i in range(len(resources))], [p["utilisation"][q] for q in resources],
                    width, label=f"{label} actors")
    axes[3].axhline(1.0, ls="--", c="k", lw=1)
    axes[3].set_yscale("log")
    axes[3].set_xticks([i + width for i in range(len(resources))], [q.replace("_", "\n") for q in resources])
    axes[3].set_title(f"projected utilisation (bottleneck at 1024: {r['bottleneck_at_1024']})")
    axes[3].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _capacity(cfg, quick: bool, steps_per_s: float, honour_flow: bool, as_json: bool, out: Path | None,
              learner_nice: int = 0, actor_processes: int | None = None) -> None:
    import dataclasses

    from benchmarks.capacity import FULL, QUICK, run_capacity

    budget = QUICK if quick else FULL
    if actor_processes is not None:
        budget = dataclasses.replace(budget, processes=actor_processes)
    results = run_capacity(cfg, budget, steps_per_s=steps_per_s, honour_flow=honour_flow,
                           progress=lambda phase: log.info("capacity: %s", phase), learner_nice=learner_nice)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "capacity.json").write_text(json.dumps(results, indent=2))
        plot_capacity(results, out / "capacity.png")
    if as_json:
        typer.echo(json.dumps(results))
    else:
        _print_capacity(results)


def bench(
    quick: Annotated[bool, typer.Option(help="Short windows (a few minutes) instead of steadier ones.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as JSON.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write bench.json and bench.png (with --capacity: "
                                                  "capacity.json and capacity.png) to this folder.")] = None,
    config: Annotated[Path | None, typer.Option(help="Run config (TOML) to benchmark with.")] = None,
    capacity: Annotated[bool, typer.Option(help="Instead: how many actors one replay (durable log on), router and "
                                                "learner carry, with synthetic actors, and a model projected to "
                                                "64, 256 and 1024 actors.")] = False,
    actor_steps_per_s: Annotated[float, typer.Option(min=0.1, help="With --capacity: env steps (rows) a second each "
                                                                   "synthetic actor publishes (a real actor's "
                                                                   "rate).")] = 100.0,
    honour_flow: Annotated[bool, typer.Option(help="With --capacity: synthetic actors pause while the replay raises "
                                                   "back-pressure, as real actors do (off: they only count "
                                                   "it).")] = True,
    learner_nice: Annotated[int, typer.Option(min=0, max=19, help="With --capacity: the learner's niceness (every "
                                                                  "thread and its session group), so that on one "
                                                                  "small host it takes only the CPU that the "
                                                                  "replay, the router and the synthetic actors "
                                                                  "leave.")] = 0,
    actor_processes: Annotated[int | None, typer.Option(min=1, max=64, help="With --capacity: worker processes the "
                                                                            "synthetic actors are spread over "
                                                                            "(default: the budget's, 2).")] = None,
) -> None:
    """Measure MAC against bare loops and Stable-Baselines3 DDPG, as ratios from one run (or, with --capacity,
    how many actors the services carry)."""
    from rich.progress import Progress

    from benchmarks.figures import FULL, QUICK, run_bench

    cfg = load_config(config)
    if capacity:
        _capacity(cfg, quick, actor_steps_per_s, honour_flow, as_json, out, learner_nice, actor_processes)
        return
    budget = QUICK if quick else FULL
    with Progress(transient=True) as progress:
        task = progress.add_task("bench", total=None)

        def advance(name: str, phases: int) -> None:
            progress.update(task, total=phases, description=name)
            progress.advance(task)

        results = run_bench(cfg, budget, progress=advance)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench.json").write_text(json.dumps(results, indent=2))
        plot(results, out / "bench.png")
    if as_json:
        typer.echo(json.dumps(results))
    else:
        _print_table(results)
