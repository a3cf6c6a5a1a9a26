"""Pictures for the command line (matplotlib, drawn off-screen to PNG files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_opf(case, result, path: str | Path) -> Path:
    """Voltage profile and branch loadings of an OPF dispatch's AC check, to a PNG."""
    plt = _pyplot()
    ac = result.ac_check
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6.5), constrained_layout=True)
    buses = case.bus_numbers
    x = np.arange(buses.size)
    lo, hi = ac.vmin_limit, ac.vmax_limit
    bad = (ac.vm < lo) | (ac.vm > hi)
    top = np.where(np.isfinite(hi), hi, np.nanmax(np.r_[ac.vm, lo]) + 0.05)
    ax1.fill_between(x, lo, top, step="mid", color="tab:green", alpha=0.08,
                     label=ac.describe_voltage_limits())
    ax1.plot(x, ac.vm, "o-", ms=3, lw=1, color="tab:blue", label="AC check |V|")
    if result.vm is not None:
        ax1.plot(x, result.vm, "x", ms=4, color="tab:orange", label="SOCP sqrt(w)")
    ax1.plot(x[bad], ac.vm[bad], "o", ms=6, mfc="none", color="tab:red", label="violation")
    ax1.set_xticks(x[:: max(1, buses.size // 30)], buses[:: max(1, buses.size // 30)])
    ax1.set_xlabel("bus")
    ax1.set_ylabel("|V| (p.u.)")
    ax1.legend(loc="best", fontsize=8)
    state = "converged" if ac.converged else f"not converged (mismatch {ac.mismatch:.1e})"
    ax1.set_title(f"{case.name} {result.formulation.upper()} OPF: {result.objective:.2f} $/h, "
                  f"shed {result.shed_total_mw:.2f} MW, losses {ac.losses_mw:.2f} MW; "
                  f"AC check {state}", fontsize=10)
    if np.isfinite(ac.loading_pct).any():
        load = np.nan_to_num(ac.loading_pct)
        rows = np.arange(1, load.size + 1)
        colors = np.where(load > 100, "tab:red", "tab:blue")
        ax2.bar(rows, load, color=colors, width=0.8)
        ax2.axhline(100, color="k", lw=0.8, ls="--")
        ax2.set_xlabel("branch (row in the case file)")
        ax2.set_ylabel("loading (% of rateA)")
    else:                       # an empty chart would read as "every branch unloaded"
        ax2.axis("off")
        ax2.text(0.5, 0.5, "no thermal ratings in the case (rateA = 0 on every branch): "
                 "branch loadings are undefined", ha="center", va="center",
                 transform=ax2.transAxes, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_simulation(log: list[dict], agents: list[str], v_band: tuple[float, float],
                    path: str | Path, title: str = "") -> Path:
    """Voltages, costs, attack bursts and flags, islanding and shedding over time, per MG."""
    plt = _pyplot()
    steps = np.array([row["step"] for row in log])
    fig, axes = plt.subplots(5, 1, figsize=(11, 12), sharex=True, constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ax = axes[0]
    for i, a in enumerate(agents):
        lo = [row["mg"][a]["vm_min"] for row in log]
        hi = [row["mg"][a]["vm_max"] for row in log]
        ax.fill_between(steps, lo, hi, color=colors[i % len(colors)], alpha=0.25)
        ax.plot(steps, lo, color=colors[i % len(colors)], lw=1, label=f"{a} V min / max")
        ax.plot(steps, hi, color=colors[i % len(colors)], lw=1)
    for b in v_band:
        ax.axhline(b, color="k", ls="--", lw=0.8)
    ax.set_ylabel("|V| (p.u.)")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    ax = axes[1]
    for i, a in enumerate(agents):
        ax.plot(steps, [row["mg"][a]["cost"] for row in log], color=colors[i % len(colors)],
                lw=1.2, label=f"{a} cost")
        ax.plot(steps, [row["mg"][a]["reference_cost"] for row in log], ls=":",
                color=colors[i % len(colors)], lw=1)
    ax.set_ylabel("operating cost ($/h)\n(dotted: no-MTD)")
    ax.legend(fontsize=7, ncol=4)
    ax = axes[2]
    for i, a in enumerate(agents):
        ax.plot(steps, [row["mg"][a].get("imbalance_mw", 0.0) for row in log],
                color=colors[i % len(colors)], lw=1, label=a)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel("import imbalance (MW)\n(metered - scheduled)")
    ax.legend(fontsize=7, ncol=4)
    ax = axes[3]
    for i, a in enumerate(agents):
        y = len(agents) - i
        for row in log:
            info = row["mg"][a]
            if info["attack"]["active"]:
                col = "tab:red" if info["attack"]["kind"] == "stealthy" else "tab:orange"
                ax.barh(y, 1, left=row["step"] - 0.5, height=0.6, color=col, alpha=0.5)
        flags = [row["step"] for row in log if row["mg"][a]["detector"]["flag"]]
        ax.plot(flags, [y] * len(flags), "k|", ms=10)
        ax.plot(steps, [y - 0.35 + 0.7 * row["mg"][a]["detector"]["score"] for row in log],
                color="tab:blue", lw=0.8)
    ax.set_yticks(range(len(agents), 0, -1), agents)
    ax.set_ylabel("attacks (red stealthy,\norange sparse), flags |,\nscore (blue)")
    ax = axes[4]
    for i, a in enumerate(agents):
        y = len(agents) - i
        iso = [row["step"] for row in log if row["mg"][a]["islanded"]]
        ax.barh([y] * len(iso), 1, left=np.array(iso) - 0.5, height=0.6, color="tab:purple",
                alpha=0.6)
        shed = [row["mg"][a]["shed_mw"] for row in log]
        if max(shed) > 0:
            ax.plot(steps, y - 0.3 + 0.6 * np.array(shed) / max(shed), color="k", lw=0.8)
    ax.set_yticks(range(len(agents), 0, -1), agents)
    ax.set_ylabel("islanded (purple),\nload shed (line)")
    ax.set_xlabel("step (30 min)")
    if title:
        fig.suptitle(title, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_training_curves(rows: list[dict], path: str | Path, title: str = "") -> Path:
    """Episodic reward, stealthy burst recall and FPR per round and MG (``fig:detrate_quality``
    style), from a run's metrics rows."""
    plt = _pyplot()
    rounds = np.array([r["round"] for r in rows])
    agents = list(rows[0]["clients"]) if rows else []
    figs = [("episodic_reward", "episodic reward"),
            ("stealthy_burst_recall", "stealthy burst recall"),
            ("sparse_burst_recall", "sparse burst recall"), ("fpr", "false-positive rate")]
    fig, axes = plt.subplots(len(figs), 1, figsize=(10, 2.6 * len(figs)), sharex=True,
                             constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, label) in zip(axes, figs):
        for i, a in enumerate(agents):
            y = np.array([r["clients"][a].get(key, np.nan) for r in rows], float)
            ax.plot(rounds, y, color=colors[i % len(colors)], lw=0.8, alpha=0.45,
                    label=a if y.size < 5 else None)
            if y.size >= 5:
                k = min(10, y.size)
                smooth = np.convolve(np.nan_to_num(y, nan=np.nanmean(y)), np.ones(k) / k,
                                     mode="valid")
                ax.plot(rounds[k - 1:], smooth, color=colors[i % len(colors)], lw=1.6,
                        label=a)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if agents:
        axes[0].legend(fontsize=8, ncol=len(agents), loc="lower right")
    axes[-1].set_xlabel("federation round")
    if title:
        fig.suptitle(title, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_evaluation(result: dict, path: str | Path) -> Path:
    """The evaluated policies side by side: reward, stealthy and sparse burst recall, FPR."""
    plt = _pyplot()
    pols = list(result["policies"])
    figs = [("mean_reward", "mean reward"), ("stealthy_burst_recall", "stealthy burst recall"),
            ("sparse_burst_recall", "sparse burst recall"), ("mean_fpr", "FPR"),
            ("delta_cost_pct", "cost increment (%)")]
    fig, axes = plt.subplots(1, len(figs), figsize=(3.2 * len(figs), 3.4),
                             constrained_layout=True)
    for ax, (key, label) in zip(axes, figs):
        vals = [result["policies"][p].get(key, np.nan) for p in pols]
        # the deployed policy red, its sampled and ablated variants orange, the baselines blue
        ax.bar(range(len(pols)), vals, color=["tab:red" if p == "trained" else "tab:orange"
                                              if p.startswith("trained") else "tab:blue"
                                              for p in pols])
        ax.set_xticks(range(len(pols)), pols, rotation=45, ha="right", fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.axhline(0, color="k", lw=0.6)
    fig.suptitle(f"{result['preset']}, {result['episodes']} held-out episodes", fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
