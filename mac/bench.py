"""`mac bench`: MAC's throughput side by side with bare in-process loops and Stable-Baselines3 DDPG.

The measuring is `benchmarks.figures` (its docstring lists the figures); this command picks the budget, shows
progress, prints the table and writes bench.json and bench.png.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from common.config import load_config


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
    t.add_row(f"replay ingest/s: durable log on vs off (same size, {r['rounds']} runs each, in turns)",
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
    t.add_row(f"system env steps/s vs the limit of {lim['cores']} cores (env {r['bare_parts']['env_step_ms']:.2f} + "
              f"encode {r['bare_parts']['encode_ms_per_image']:.2f} + {lim['updates_per_env_step']:.2f} updates: "
              f"{lim['per_step_ms']:.2f} ms a step)", f"{max(s['env_steps_per_s'] for s in r['scaling']):.0f}",
              f"{r['system_limit_steps_per_s']:.0f}", f"{r['system_efficiency']:.2f}")
    for s in r["scaling"]:
        t.add_row(f"system, {s['actors']} actor(s) x {s['envs_per_actor']} env(s): steps/s | updates/s | lag mean",
                  f"{s['env_steps_per_s']:.0f}", f"{s['updates_per_s']:.0f}", _f(s["policy_lag_mean"]))
    Console().print(t)


def _f(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    ratios = {"actor\noverhead": (r["actor_overhead_ratio"], 0.9), "learner": (r["learner_ratio"], 0.9),
              "system vs\nlimit": (r["system_efficiency"], 0.85), "vs SB3\nsteps": (r["vs_sb3_steps_ratio"], 3.0)}
    axes[0].bar(list(ratios), [v for v, _ in ratios.values()],
                color=["tab:blue", "tab:orange", "tab:olive", "tab:green"])
    axes[0].scatter(list(ratios), [g for _, g in ratios.values()], marker="_", s=600, c="k", zorder=3, label="goal")
    axes[0].legend()
    axes[0].set_title("ratios against their goals")
    n = [f"{s['actors']}x{s['envs_per_actor']}" for s in r["scaling"]]
    axes[1].plot(n, [s["env_steps_per_s"] for s in r["scaling"]], "o-", label="env steps/s")
    axes[1].plot(n, [s["updates_per_s"] for s in r["scaling"]], "s-", label="updates/s")
    axes[1].axhline(r["system_limit_steps_per_s"], ls=":", c="gray", label="limit of the cores")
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench(
    quick: Annotated[bool, typer.Option(help="Short windows (a few minutes) instead of steadier ones.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as JSON.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write bench.json and bench.png to this folder.")] = None,
    config: Annotated[Path | None, typer.Option(help="Run config (TOML) to benchmark with.")] = None,
) -> None:
    """Measure MAC against bare loops and Stable-Baselines3 DDPG, as ratios from one run."""
    from rich.progress import Progress

    from benchmarks.figures import FULL, QUICK, run_bench

    cfg = load_config(config)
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
