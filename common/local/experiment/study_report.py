"""The co-design study's outputs from its figures (`study.run_study`'s "codesign" dict): the plots, report.md's
co-design section, summary.json's "codesign" part, and the robustness table. Reads no policy, flies nothing.

    codesign_success.png     success against gap width per body (the co-design curve), scripted pilot dashed
    codesign_slack.png       success against slack, (gap - narrowest body width) / 2
    codesign_energy.png      energy per successful flight against gap width
    codesign_xi_profile.png  mean xi against distance to the wall, a line per gap width, a panel per body
    codesign_pareto.png      success against energy per successful flight, a point per body and width
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.local.experiment.report import COLORS
from common.persist import atomic_write

REPORT_SECTION = "## Co-design study"  # report.md's part the study writes: from this heading to the end
PLOTS = ("codesign_success.png", "codesign_slack.png", "codesign_energy.png", "codesign_xi_profile.png",
         "codesign_pareto.png")


def _num(v) -> float:
    return np.nan if v is None else float(v)


def make_study_plots(out: Path, codesign: dict) -> list[str]:
    """Write the study's plots (PLOTS) into `out`; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bodies, scripted = codesign["bodies"], codesign["scripted"]

    def curve(ax, xkey: str, ykey: str, sdkey: str | None, xlabel: str, ylabel: str) -> None:
        for body, rows in bodies.items():
            x = [r[xkey] for r in rows]
            y = [_num(r[ykey]) for r in rows]
            sd = [_num(r[sdkey]) for r in rows] if sdkey else None
            ax.errorbar(x, y, yerr=sd, marker="o", capsize=3, color=COLORS[body],
                        label=f"{body} ({rows[0]['runs']} seeds)" if rows else body)
            if ykey == "success_rate_mean":  # every seed, faint
                for k in range(rows[0]["runs"] if rows else 0):
                    ax.plot(x, [r["success_per_run"][k] for r in rows], ".", color=COLORS[body], alpha=0.35)
            if body in scripted:
                sx = [r[xkey] for r in scripted[body]]
                skey = "success_rate" if ykey.startswith("success") else ykey.removesuffix("_mean")
                ax.plot(sx, [_num(r[skey]) for r in scripted[body]], "--", color=COLORS[body], alpha=0.8,
                        label=f"{body}: scripted pilot")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)

    names = []
    for fname, xkey, ykey, sdkey, xlabel, ylabel in (
            ("codesign_success.png", "gap_width_m", "success_rate_mean", "success_rate_sd", "gap width (m)",
             "success (mean ± sd over seeds)"),
            ("codesign_slack.png", "slack_m", "success_rate_mean", "success_rate_sd",
             "slack per side (m): (gap - narrowest body width) / 2", "success (mean ± sd over seeds)"),
            ("codesign_energy.png", "gap_width_m", "energy_per_success_j", "energy_per_success_j_sd",
             "gap width (m)", "energy per successful flight (J; pooled, ± sd over seeds)")):
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        curve(ax, xkey, ykey, sdkey, xlabel, ylabel)
        if ykey.startswith("success"):
            ax.set_ylim(-0.02, 1.02)
        if xkey == "slack_m":
            ax.axvline(0.0, color="k", lw=0.8)
        elif ykey.startswith("success"):
            for body, w in codesign["body_width_m"].items():
                ax.axvline(w, color=COLORS[body], lw=0.6, ls=":")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=100)
        plt.close(fig)
        names.append(fname)

    edges = np.asarray(codesign["settings"]["profile_edges_m"])
    centres = (edges[:-1] + edges[1:]) / 2
    fig, axes = plt.subplots(1, max(1, len(bodies)), figsize=(4.2 * max(1, len(bodies)), 3.6), sharey=True,
                             squeeze=False)
    for ax, (body, rows) in zip(axes[0], bodies.items(), strict=False):
        cmap = matplotlib.colormaps["viridis"]
        for k, r in enumerate(rows):
            ax.plot(centres, [_num(v) for v in r["xi_profile"]["mean_xi"]], ".-", ms=3,
                    color=cmap(k / max(1, len(rows) - 1)), label=f"{r['gap_width_m']:.2f} m")
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlim(edges[-1], edges[0])  # flying toward the wall: distance falls from left to right
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(body)
        ax.set_xlabel("distance to the wall plane (m)")
        if rows:
            ax.legend(fontsize=7, title="gap", title_fontsize=7)
    axes[0][0].set_ylabel("mean xi (0 = X, 1 = H)")
    fig.tight_layout()
    fig.savefig(out / "codesign_xi_profile.png", dpi=100)
    plt.close(fig)
    names.append("codesign_xi_profile.png")

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for body, rows in bodies.items():
        e = [_num(r["energy_per_success_j"]) for r in rows]
        s = [r["success_rate"] for r in rows]
        ax.plot(e, s, "o-", color=COLORS[body], label=body, lw=0.8)
        for r, x, y in zip(rows, e, s, strict=True):
            if np.isfinite(x):
                ax.annotate(f"{r['gap_width_m']:.2f}", (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        if body in scripted:
            ax.plot([_num(r["energy_per_success_j"]) for r in scripted[body]],
                    [r["success_rate"] for r in scripted[body]], "o--", mfc="none", color=COLORS[body], lw=0.6,
                    label=f"{body}: scripted pilot")
    ax.set_xlabel("energy per successful flight (J, pooled over seeds)")
    ax.set_ylabel("success (pooled over seeds)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("success against energy; labels: gap width (m)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "codesign_pareto.png", dpi=100)
    plt.close(fig)
    names.append("codesign_pareto.png")
    return names


def _f(v, fmt: str = ".2f", none: str = "-") -> str:
    return none if v is None else format(v, fmt)


def _pm(mean, sd, fmt: str = ".2f") -> str:
    return "-" if mean is None else f"{mean:{fmt}} ± {sd:{fmt}}"


def robustness_markdown(entries: list[dict]) -> str:
    """One table: a row per condition, a column per policy (its `label`, else "<body> s<seed>"), each cell the
    success and its 95 % Wilson interval ("n/a" where the condition does not apply)."""
    if not entries:
        return ""
    head = "| condition | " + " | ".join(e.get("label") or f"{e['body']} s{e['seed']}" for e in entries) + " |"
    lines = [head, "|---|" + "---|" * len(entries)]
    for k, row in enumerate(entries[0]["conditions"]):
        cells = []
        for e in entries:
            c = e["conditions"][k]
            if "skipped" in c:
                cells.append("n/a")
            else:
                lo, hi = c["success_ci95"]
                cells.append(f"{c['success_rate']:.2f} ({lo:.2f}-{hi:.2f})")
        lines.append(f"| {row['condition']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def study_markdown(codesign: dict, plots: list[str]) -> str:
    """report.md's co-design section (from REPORT_SECTION on)."""
    st = codesign["settings"]
    widths = st["widths"]
    key_w = 0.5 if 0.5 in widths else widths[len(widths) // 2]  # the single-figure columns: the paper's gap
    ki = widths.index(key_w)
    wcols = " | ".join(f"{w:.2f} m" for w in widths)
    sep = "|---" * (3 + len(widths)) + "|"
    bw = ", ".join(f"{b} {w:.3f} m" for b, w in codesign["body_width_m"].items())
    lines = [REPORT_SECTION, "",
             f"Every run's policy flown at gap widths {', '.join(f'{w:.2f}' for w in widths)} m on the same "
             f"{st['episodes']} scenes from seed {st['seed']} (a block used for nothing else; only the gap's width "
             f"differs between widths), normal start, {st['max_steps']}-step limit, deterministic actor; the "
             "scripted pilot (privileged state, squeezing before the wall when it can) on the same scenes is the "
             f"ceiling. Narrowest body widths (slack = (gap - this) / 2): {bw}.", "",
             "### Per run: success at each gap width", "",
             f"| body | seed | env steps | {wcols} | energy per success at {key_w:.2f} m (J) | "
             f"xi onset at {key_w:.2f} m (m before the wall) |", sep + "---|---|"]
    for r in codesign["runs"]:
        sw = r["sweep"]
        lines.append(f"| {r['body']} | {r['seed']} | {r['steps']:,} | "
                     + " | ".join(f"{w['success_rate']:.2f}" for w in sw)
                     + f" | {_f(sw[ki]['energy_per_success_j'], '.0f')} | {_f(sw[ki]['xi_onset_distance_m'])} |")
    for body, rows in codesign["scripted"].items():
        lines.append(f"| {body} | scripted | - | " + " | ".join(f"{w['success_rate']:.2f}" for w in rows)
                     + f" | {_f(rows[ki]['energy_per_success_j'], '.0f')} | "
                       f"{_f(rows[ki]['xi_onset_distance_m'])} |")
    lines += ["", "### Per run: energy per successful flight (J) / mean xi at the wall", "",
              f"| body | seed | {wcols} |", "|---" * (2 + len(widths)) + "|"]
    for r in codesign["runs"]:
        lines.append(f"| {r['body']} | {r['seed']} | " + " | ".join(
            f"{_f(w['energy_per_success_j'], '.0f')} / {_f(w['mean_xi_at_wall'])}" for w in r["sweep"]) + " |")
    lines += ["", "### Per body: mean ± sd over seeds, success also pooled over every episode (95 % interval)", "",
              "| body | gap (m) | slack (m) | seeds | success | pooled | scripted pilot | gap passes | collisions | "
              "energy per success (J) | xi at the wall | xi onset (m) |", "|---" * 12 + "|"]
    for body, rows in codesign["bodies"].items():
        script = {w["gap_width_m"]: w for w in codesign["scripted"].get(body, [])}
        for w in rows:
            lo, hi = w["success_ci95"]
            kinds = ", ".join(f"{k} {v}" for k, v in w["collisions_by_kind"].items() if v) or "none"
            sp = script.get(w["gap_width_m"])
            lines.append(f"| {body} | {w['gap_width_m']:.2f} | {w['slack_m']:+.3f} | {w['runs']} | "
                         f"{_pm(w['success_rate_mean'], w['success_rate_sd'])} | {w['success_rate']:.2f} "
                         f"({lo:.2f}-{hi:.2f}) | {_f(sp and sp['success_rate'])} | "
                         f"{_pm(w['gap_pass_rate_mean'], w['gap_pass_rate_sd'])} | {kinds} | "
                         f"{_f(w['energy_per_success_j'], '.0f')} | "
                         f"{_pm(w['mean_xi_at_wall_mean'], w['mean_xi_at_wall_sd'])} | "
                         f"{_pm(w['xi_onset_distance_m_mean'], w['xi_onset_distance_m_sd'])} |")
    if codesign["robustness"]:
        rob = list(codesign["robustness"].values())
        lines += ["", "### Robustness without retraining (each body's best seed)", "",
                  f"{st['robust_episodes']} scenes per condition from seed {st['seed']}; "
                  "the gap is the paper's 0.50 m but in the width row; n/a: the policy sees no depth. Success "
                  "(95 % interval):", "", robustness_markdown(rob)]
    wall = codesign["wall_s"]
    lines += ["", "### Plots", ""] + [f"![{p}]({p})" for p in plots]
    lines += ["", "### Wall time", "",
              f"Training {wall['training'] / 3600:.2f} h (all runs); sweeps {wall['sweeps'] / 3600:.2f} h, scripted "
              f"pilot {wall['scripted'] / 60:.1f} min, robustness {wall['robustness'] / 3600:.2f} h (evaluation time "
              "of each figure, summed; kept figures count their first computation)."]
    return "\n".join(lines) + "\n"


def write_study_outputs(out: Path, codesign: dict) -> list[str]:
    """summary.json's "codesign" part (the rest of the file kept), the plots, report.md's co-design section (the
    experiment's own sections kept), robustness.json and robustness.md; returns the plots' names."""
    out = Path(out)
    summary_file = out / "summary.json"
    try:
        summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    except json.JSONDecodeError:
        summary = {}
    summary["codesign"] = codesign
    text = json.dumps(summary, indent=1)
    atomic_write(summary_file, lambda tmp: tmp.write_text(text), keep_previous=False)
    plots = make_study_plots(out, codesign)
    report = out / "report.md"
    head = report.read_text() if report.exists() else f"# Study `{out.name}`\n"
    head = head.split("\n" + REPORT_SECTION, 1)[0].rstrip("\n") + "\n\n"
    report.write_text(head + study_markdown(codesign, plots))
    if codesign["robustness"]:
        rob = list(codesign["robustness"].values())
        (out / "robustness.json").write_text(json.dumps(rob, indent=1))
        (out / "robustness.md").write_text(robustness_markdown(rob) + "\n")
    return plots
