"""The paper's studies that need no training: the Byzantine robustness study on synthetic
updates (``fig:bzt``; the same study on real PPO updates needs the trainer).

Honest updates are drawn around a common mean: ``u_i = mu + e_i`` with ``||mu|| ~ 1`` and
``||e_i|| ~ spread`` (default 0.3); the first ``byzantine`` clients replace theirs with each
attack of :mod:`fedrl.federation.byzantine` in turn. Honest clients — one cluster, one
policy, similar returns — report a reward ``N(100, 2^2)`` and a detection quality
``N(0.7, 0.01^2)``;
attackers report like honest clients except ``score_lying``, which claims the best reward and a
quality of 1. Per attack and rule: the aggregation error
``||agg - mean(honest)||_2`` (mean over seeds), each attack's deviation
``||u_byz - mean(honest)|| / mean ||u_honest||``, and each rule's error reduction relative to
FedAvg, ``1 - err / err_fedavg``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fedrl.federation.aggregation import ClientReport, make_aggregator
from fedrl.federation.byzantine import ATTACKS, ByzantineClient, ByzantineSchedule

RULE_SETTINGS = {"fedavg": {}, "median": {}, "trimmed_mean": {"beta": 0.25}, "krum": {"f": 1},
                 "reward_weighted": {"beta": 0.25}}


def byzantine_study(*, dim: int = 1000, clients: int = 4, byzantine: int = 1, seeds: int = 20,
                    spread: float = 0.3, reward_sd: float = 2.0, quality_sd: float = 0.01,
                    attacks: tuple[str, ...] | None = None,
                    rules: dict[str, dict] | None = None, seed: int = 0) -> dict:
    """Run the study; returns a JSON-ready dict (``errors``, ``deviation``, ``reduction``)."""
    if not 1 <= byzantine < clients:
        raise ValueError(f"need 1 <= byzantine < clients, got {byzantine} of {clients}")
    if dim < 1 or seeds < 1:
        raise ValueError("dim and seeds must be >= 1")
    attacks = tuple(attacks or ATTACKS)
    rules = dict(rules or RULE_SETTINGS)
    if "krum" in rules:
        rules["krum"] = {"f": byzantine}
    aggs = {name: make_aggregator(name, **params) for name, params in rules.items()}
    errors = {a: {r: [] for r in rules} for a in attacks}
    deviation = {a: [] for a in attacks}
    excluded = {a: [] for a in attacks}
    root = np.random.default_rng(seed)
    for _ in range(seeds):
        rng = np.random.default_rng(root.integers(2 ** 63))
        mu = rng.normal(size=dim) / np.sqrt(dim)
        honest_all = mu + rng.normal(scale=spread / np.sqrt(dim), size=(clients, dim))
        reports = [ClientReport(reward=float(rng.normal(100, reward_sd)),
                                quality=float(np.clip(rng.normal(0.7, quality_sd), 0, 1)),
                                n_samples=48) for _ in range(clients)]
        byz = list(range(byzantine))
        honest_idx = [i for i in range(clients) if i not in byz]
        target = honest_all[honest_idx].mean(axis=0)
        benign_norm = float(np.mean(np.linalg.norm(honest_all[honest_idx], axis=1)))
        for attack in attacks:
            params = {"f": byzantine} if attack == "alie" else {}
            sched = ByzantineSchedule([ByzantineClient(b, attack, 0, params) for b in byz])
            ups, reps, _ = sched.apply(honest_all, reports, 0, rng)
            deviation[attack].append(float(np.linalg.norm(ups[0] - target)) / benign_norm)
            for name, agg in aggs.items():
                out, diag = agg(ups, reps)
                errors[attack][name].append(float(np.linalg.norm(out - target)))
                if name == "reward_weighted":
                    excluded[attack].append(sorted(diag.get("excluded", {})) == byz)
    mean_err = {a: {r: float(np.mean(v)) for r, v in d.items()} for a, d in errors.items()}
    reduction = {a: {r: (1.0 - e / d["fedavg"]) if d.get("fedavg", 0) > 0 else None
                     for r, e in d.items()} for a, d in mean_err.items()}
    return {"dim": dim, "clients": clients, "byzantine": byzantine, "seeds": seeds,
            "spread": spread, "rules": rules, "errors": mean_err,
            "deviation_ratio": {a: float(np.mean(v)) for a, v in deviation.items()},
            "reduction_vs_fedavg": reduction,
            "reward_weighted_excluded_the_attacker": {a: float(np.mean(v))
                                                      for a, v in excluded.items()}}


def plot_byzantine(result: dict, path: str | Path) -> Path:
    """Grouped bars: aggregation error per attack and rule (log scale)."""
    from fedrl.plots import _pyplot
    plt = _pyplot()
    attacks = list(result["errors"])
    rules = list(result["rules"])
    fig, ax = plt.subplots(figsize=(11, 4.5), constrained_layout=True)
    width = 0.8 / len(rules)
    x = np.arange(len(attacks))
    for j, r in enumerate(rules):
        vals = [max(result["errors"][a][r], 1e-12) for a in attacks]
        ax.bar(x + (j - (len(rules) - 1) / 2) * width, vals, width, label=r)
    ax.set_yscale("log")
    labels = [f"{a}\n(dev. {result['deviation_ratio'][a]:.2f}x)" for a in attacks]
    ax.set_xticks(x, labels)
    ax.set_ylabel("||aggregate - mean(honest)||")
    ax.set_title(f"{result['clients']} clients, {result['byzantine']} Byzantine, d = "
                 f"{result['dim']}, {result['seeds']} seeds")
    ax.legend(ncol=len(rules), fontsize=8)
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
