"""The paper's experiments ("Simulation Results and Discussion"), each one function that trains
(or reuses) runs through a :class:`~fedrl.studies.runs.RunStore`, evaluates them on held-out
episodes and writes ``OUT/<study>/``: CSV and markdown tables, PNG figures, ``result.json``
(``result``: every figure as ``[mean, std]`` over seeds; ``samples``: the same keys, each
figure's per-seed values in the order the seeds were taken).

=================  ====================================================================
``fl-vs-local``    ``tab:flnofl_real`` and ``fig:detrate_quality``: FL against Non-FL
                   (``local`` mode), with the cross-MG transfer of the encoder
``aggregation``    ``tab:agg`` and ``fig:confusion``: the five rules
``byzantine``      ``fig:bzt`` on real PPO encoder updates: each attack's deviation, each
                   rule's aggregation error against FedAvg, and the attacker's effect on
                   the trained defender per rule
``islanding``      ``tab:island_real`` and ``tab:fl_improvements`` (from the FL / Non-FL runs)
``detection``      the "FDI-Detection Performance" figures per MG (from the FL runs)
``sensitivity``    ``fig:tornado``: detection quality and recall over eight parameters
``privacy``        reward and recall against epsilon over sigma_DP, and the per-round cost of
                   DP and of each rule (the paper promises it, shows none)
=================  ====================================================================

The paper's own numbers are in :data:`PAPER`, transcribed from its tables and text.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fedrl.federation.aggregation import make_aggregator
from fedrl.studies.report import Table, mean_std, seed_samples
from fedrl.studies.runs import RunStore, StoredRun
from fedrl.train.config import RULES, TrainConfig

# --------------------------------------------------------------------------- the paper
PAPER = {
    "flnofl": {  # tab:flnofl_real: (Non-FL, FL)
        "ieee30": {"recall_pct": (54.20, 54.81), "eta_q": (0.696, 0.698),
                   "mean_fpr": (0.013, 0.014), "transfer_drop_pp": (1.17, 0.89)},
        "ieee118": {"recall_pct": (54.56, 55.28), "eta_q": (0.646, 0.621),
                    "mean_fpr": (0.088, 0.142), "transfer_drop_pp": (5.36, 1.61)}},
    "agg": {  # tab:agg: reward, recall %, detection quality
        "ieee30": {"fedavg": (1797.3, 55.3, 0.701), "median": (1783.3, 54.9, 0.697),
                   "trimmed_mean": (1767.7, 54.7, 0.698), "krum": (1818.1, 55.0, 0.698),
                   "reward_weighted": (1807.3, 54.9, 0.698)},
        "ieee118": {"fedavg": (1083.2, 56.5, 0.638), "median": (929.2, 59.0, 0.610),
                    "trimmed_mean": (1099.7, 57.1, 0.623), "krum": (1114.3, 57.1, 0.635),
                    "reward_weighted": (979.5, 58.4, 0.637)}},
    "bzt": {"deviation": {"scaled": 130.79, "gaussian": 62.18, "sign_flip": 29.03,
                          "label_flip": 21.79},
            "reward_weighted_error_reduction_pct": 98.62},
    "island": {  # tab:island_real, 118-bus: (Non-FL, FL)
        "events": (2811, 4649), "attack_triggered_pct": (76.6, 77.8),
        "mean_duration": (4.06, 4.08), "median_duration": (4, 4), "shed_mwh": (1.79, 2.97),
        "neighbour_co_island_pct": (None, 20.3), "neighbour_vm_min": (None, 0.943),
        "neighbour_cost_shift": (None, 3199.66)},
    "fl_improvements": {  # tab:fl_improvements per MG 1-4
        "ieee30": {"delta_cost_pct": (-39.33, 9.31, -5.71, -9.28),
                   "delta_shed_mw": (0.11, -0.03, 0.02, -0.09),
                   "delta_alpha_iso_pct": (32.51, -8.76, 6.90, -24.90),
                   "recall_improvement_pct": (1.47, 0.43, 0.86, 1.74)},
        "ieee118": {"delta_cost_pct": (-10.60, -12.34, -8.59, -1.88),
                    "delta_shed_mw": (0.59, 0.25, 0.16, 0.16),
                    "delta_alpha_iso_pct": (129.10, 63.51, 27.48, 50.20),
                    "recall_improvement_pct": (3.89, 3.81, 4.60, 0.70)}},
    "detection": {  # "FDI-Detection Performance"
        "ieee30": {"precision": 0.993, "mean_fpr": 0.0135,
                   "sparse_step_recall": (0.101, 0.101, 0.088, 0.081),
                   "sparse_burst_recall": (0.962, 0.965, 0.958, 0.961),
                   "stealthy_burst_recall_at_least": 0.95},
        "ieee118": {"precision": 0.937, "mean_fpr": 0.142,
                    "sparse_step_recall": (0.108, 0.036, 0.082, 0.063),
                    "sparse_burst_recall": (0.968, 0.952, 0.960, 0.955),
                    "stealthy_burst_recall_at_least": 0.95}},
}

STUDIES = ("fl-vs-local", "aggregation", "byzantine", "islanding", "detection", "sensitivity",
           "privacy")
ATTACKS = ("scaled", "gaussian", "sign_flip", "label_flip")
DP_SIGMAS = (0.0, 0.001, 0.01, 0.05)
RULE_PARAMS = {"trimmed_mean": {"beta": 0.25}, "reward_weighted": {"beta": 0.25},
               "krum": {"f": 1}}


@dataclass
class Settings:
    """How big a study is: presets, seeds (0 .. seeds-1), training rounds, evaluation episodes
    per run, and the head-training budget (rounds) of the cross-MG transfer."""

    presets: tuple[str, ...] = ("ieee30", "ieee118")
    seeds: int = 3
    rounds: int = 100
    episodes: int = 10
    transfer_rounds: int = 10
    # the MTD amplitude the transfer's fresh head starts at: below the full amplitude that
    # training starts at, since a head at full amplitude detects at the ceiling whatever
    # encoder it reads (the transfer would then measure nothing)
    transfer_init: float = 0.5
    env: dict | None = None          # environment overrides for every run (tests shrink K)

    def config(self, preset: str, seed: int, **kw) -> TrainConfig:
        return TrainConfig(preset=preset, seed=seed, rounds=self.rounds,
                           env=dict(self.env or {}), **kw)


# --------------------------------------------------------------------------- helpers
def _mg_names(run: StoredRun) -> list[str]:
    return list(run.metrics[0]["clients"])


def _pct(x: float) -> float:
    return 100.0 * x


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


class AggregationProbe:
    """Installed on a training run with a Byzantine client: on the very uploads the server
    aggregates each round, every rule's output and its L2 error against the mean of the honest
    uploads, each attacker's deviation ``||u_byz - mean(honest)|| / mean ||u_honest||``, and
    each rule's time. The run's own rule is unchanged."""

    def __init__(self, trainer) -> None:
        self.trainer = trainer
        self.inner = trainer.server.aggregate          # the in-process server's rule
        n, k = len(trainer.clients), trainer.cfg.byzantine
        self.honest = list(range(n - k))
        self.byz = list(range(n - k, n))
        self.rules = {r: make_aggregator(r, **RULE_PARAMS.get(r, {})) for r in RULES}
        self.row: dict | None = None
        trainer.server.aggregate = self

    def __call__(self, updates, reports):
        out = self.inner(updates, reports)
        u = np.asarray(updates, np.float64)
        ref = u[self.honest].mean(axis=0)
        scale = float(np.mean(np.linalg.norm(u[self.honest], axis=1)))
        row = {"honest_norm": scale,
               "deviation": [float(np.linalg.norm(u[b] - ref) / max(scale, 1e-30))
                             for b in self.byz],
               "error": {}, "seconds": {}}
        for name, rule in self.rules.items():
            t0 = time.perf_counter()
            agg, _ = rule(updates, reports)
            row["seconds"][name] = time.perf_counter() - t0
            row["error"][name] = float(np.linalg.norm(np.asarray(agg, np.float64) - ref))
        self.row = row
        return out

    def pop_row(self) -> dict | None:
        row, self.row = self.row, None
        if row is not None:
            row["round"] = self.trainer.rounds_done - 1
        return row


# --------------------------------------------------------------------------- plans
def _attack_config(s: Settings, preset: str, seed: int, attack: str) -> TrainConfig:
    """The Byzantine study's run with one ``attack`` client under the default rule: the run
    that trains with the :class:`AggregationProbe` installed."""
    return s.config(preset, seed, byzantine=1, byz_attack=attack)


def probed_keys(study: str, s: Settings) -> set[str]:
    """The keys of the runs of ``study`` that train with the aggregation probe (a worker
    process training them ahead of the study must install it: it records every round)."""
    if study != "byzantine":
        return set()
    return {_attack_config(s, p, seed, a).key() for p in s.presets for seed in range(s.seeds)
            for a in ATTACKS}


def plan(study: str, s: Settings) -> list[TrainConfig]:
    """The training runs a study needs (for the progress bar and for ``--dry-run``)."""
    out: list[TrainConfig] = []
    for p in s.presets:
        for seed in range(s.seeds):
            if study in ("fl-vs-local", "islanding"):
                out += [s.config(p, seed), s.config(p, seed, mode="local")]
            elif study in ("detection",):
                out += [s.config(p, seed)]
            elif study == "aggregation":
                out += [s.config(p, seed, aggregator=r) for r in RULES]
            elif study == "byzantine":
                out += [_attack_config(s, p, seed, a) for a in ATTACKS]
                out += [s.config(p, seed, aggregator=r) for r in RULES]
                out += [s.config(p, seed, aggregator=r, byzantine=1, byz_attack="scaled")
                        for r in RULES]
            elif study == "sensitivity":
                out += [s.config(p, seed)] + [s.config(p, seed, beta=b) for b in (0.1, 0.45)] \
                    + [s.config(p, seed, dp_sigma=x) for x in (0.01, 0.05)]
            elif study == "privacy":
                out += [s.config(p, seed, dp_sigma=x) for x in DP_SIGMAS]
    return unique_configs(out)


def unique_configs(configs: list[TrainConfig]) -> list[TrainConfig]:
    """``configs`` without repeats (by :meth:`TrainConfig.key`), in first-seen order."""
    seen, unique = set(), []
    for c in configs:
        if c.key() not in seen:
            seen.add(c.key())
            unique.append(c)
    return unique


SMOOTH = 5


def _smooth(c: np.ndarray, w: int = SMOOTH) -> np.ndarray:
    """Trailing ``w``-round mean along axis 0 (shorter windows at the start)."""
    cs = np.cumsum(c, axis=0)
    out = cs.copy()
    out[w:] = cs[w:] - cs[:-w]
    n = np.minimum(np.arange(1, c.shape[0] + 1), w).reshape(-1, *([1] * (c.ndim - 1)))
    return out / n


# --------------------------------------------------------------------------- fl vs local
def _transfer(store: RunStore, run: StoredRun, src: int, dst: int, s: Settings) -> float:
    """Stealthy burst recall of MG ``dst`` acting with the encoder trained in MG ``src``
    (frozen) under a head of its own trained from scratch for ``s.transfer_rounds`` rounds,
    starting at MTD amplitude ``s.transfer_init``, the other MGs acting with their trained
    models and not learning. Cached beside ``run``."""
    made = store.cached_json(transfer_path(run.folder.root, src, dst, s),
                             lambda: _train_transfer(store, run, src, dst, s))
    return made["stealthy_burst_recall"]


def transfer_path(run_root: Path, src: int, dst: int, s: Settings) -> Path:
    """Where :func:`_transfer` caches the transfer ``src -> dst`` of the run in ``run_root``."""
    return run_root / "transfer" / \
        f"{src}-{dst}-r{s.transfer_rounds}-e{s.episodes}-a{s.transfer_init:g}.json"


def transfers(study: str, store: RunStore, s: Settings) -> list[tuple[TrainConfig, int, int]]:
    """The cross-MG transfers ``(run config, src, dst)`` ``study`` makes: every ordered pair
    of MGs, the MG's own encoder included, on each Non-FL run (fl-vs-local with
    ``transfer_rounds > 0``; the runs must be finished)."""
    if study != "fl-vs-local" or s.transfer_rounds <= 0:
        return []
    return [t for p in s.presets for seed in range(s.seeds)
            for t in run_transfers(store, s.config(p, seed, mode="local"))]


def run_transfers(store: RunStore, cfg: TrainConfig) -> list[tuple[TrainConfig, int, int]]:
    """The cross-MG transfers ``(cfg, src, dst)`` of the Non-FL run ``cfg`` (trained now if
    it is not finished)."""
    return [(cfg, i, j) for i, j in _pairs(len(_mg_names(store.run(cfg))))]


def _pairs(n: int) -> list[tuple[int, int]]:
    """The transfers of one Non-FL run of ``n`` MGs, ``(src, dst)``: every ordered pair, each
    MG's own encoder included (the reference its drop is measured from)."""
    return [(src, dst) for dst in range(n) for src in range(n)]


def _train_transfer(store: RunStore, run: StoredRun, src: int, dst: int, s: Settings) -> dict:
    """:func:`_transfer`'s training and evaluation (the store's lock held)."""
    import torch

    from fedrl.agent.networks import load_encoder_vector
    from fedrl.train.evaluate import evaluate
    from fedrl.train.loop import Trainer

    final = run.final
    # mtd_init only shapes the fresh head: every other MG loads its trained model below
    cfg = TrainConfig.from_dict({**final["config"], "mode": "local",
                                 "rounds": s.transfer_rounds, "envs": store.envs,
                                 "mtd_init": s.transfer_init})
    tr = Trainer(cfg, None, calibration=final["calibration"])
    try:
        for k, c in enumerate(tr.clients):
            c.obs_rms.load_state_dict(final["obs_rms"][k])
            if k != dst:
                c.model.load_state_dict(final["models"][k])
        # the source MG's encoder tensors, in the order of the encoder's parameters (every MG's
        # encoder has the same architecture; only the heads differ)
        enc = torch.nn.utils.parameters_to_vector(
            [final["models"][src][n] for n, _ in tr.clients[dst].model.encoder.named_parameters(
                prefix="encoder")]).numpy()
        load_encoder_vector(tr.clients[dst].model, enc)
        for prm in tr.clients[dst].model.encoder.parameters():
            prm.requires_grad_(False)
        tr.trainable = {dst}
        tr.train()
        state = tr.final_state()
    finally:
        tr.close()
    ev = evaluate(state, episodes=s.episodes, baselines=(), trained=("trained",))
    name = state["agents"][dst]
    recall = float(ev["policies"]["trained"]["per_mg"][name]["stealthy_burst_recall"])
    if store.progress is not None:         # about 20 s each: the bar shows they advance
        store.progress("transfer", 1)
    return {"src": src, "dst": dst, "stealthy_burst_recall": recall}


def _transfer_drop(store: RunStore, run: StoredRun, s: Settings) -> float:
    """Mean over ordered pairs (i != j) of ``recall(j <- j) - recall(j <- i)`` in points: the
    same head budget on the MG's own encoder against another MG's. Non-FL only: in FL every
    MG holds the server's one encoder, so there is no other MG's encoder to move (NaN)."""
    if run.config.mode == "fl":
        return float("nan")
    recall = {(i, j): _transfer(store, run, i, j, s) for i, j in _pairs(len(_mg_names(run)))}
    drops = [recall[(j, j)] - recall[(i, j)] for i, j in recall if i != j]
    drops = [d for d in drops if np.isfinite(d)]   # an MG without stealthy bursts has no recall
    return 100.0 * float(np.mean(drops)) if drops else float("nan")


def fl_vs_local(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    t = Table("tab:flnofl_real — FL against Non-FL (ours: mean ± std over seeds; paper in "
              "brackets)", ["metric"] + [f"{p} {m}" for p in s.presets
                                         for m in ("Non-FL", "FL")])
    curves: dict = {}
    for p in s.presets:
        res[p] = {}
        for mode in ("local", "fl"):
            runs = [store.run(s.config(p, seed, mode=mode)) for seed in range(s.seeds)]
            evs = [store.evaluation(r, episodes=s.episodes) for r in runs]
            tr = [e["policies"]["trained"] for e in evs]
            res[p][mode] = {
                "stealthy_burst_recall": mean_std(x["stealthy_burst_recall"] for x in tr),
                "step_recall": mean_std(x["step_recall"] for x in tr),
                "burst_recall": mean_std(x["burst_recall"] for x in tr),
                "eta_q": mean_std(x["eta_q"] for x in tr),
                "mean_fpr": mean_std(x["mean_fpr"] for x in tr),
                "mean_reward": mean_std(x["mean_reward"] for x in tr),
                "transfer_drop_pp": mean_std(_transfer_drop(store, r, s) for r in runs)
                if s.transfer_rounds > 0 else (float("nan"), float("nan"))}
            curves[(p, mode)] = np.array([[[row["clients"][a]["episodic_reward"]
                                            for a in _mg_names(runs[0])]
                                           for row in r.metrics] for r in runs])
        res[p]["baselines"] = {b: v["mean_reward"] for b, v in store.evaluation(
            store.run(s.config(p, 0)), episodes=s.episodes,
            baselines=("zero", "max_mtd", "eta_rule", "random"),
            trained=())["policies"].items()}
    paper = PAPER["flnofl"]
    for key, label, scale in (("burst_recall", "burst recall (%)", 100.0),
                              ("step_recall", "step recall (%)", 100.0),
                              ("stealthy_burst_recall", "stealthy burst recall (%)", 100.0),
                              ("eta_q", "detection quality", 1.0),
                              ("mean_fpr", "mean FPR", 1.0),
                              ("transfer_drop_pp", "cross-MG recall drop (pp)", 1.0),
                              ("mean_reward", "mean step reward", 1.0)):
        cells = []
        for p in s.presets:
            for i, mode in enumerate(("local", "fl")):
                m, sd = res[p][mode][key]
                ref = {"step_recall": "recall_pct", "eta_q": "eta_q", "mean_fpr": "mean_fpr",
                       "transfer_drop_pp": "transfer_drop_pp"}.get(key)
                cell = f"{m * scale:.3f} ± {sd * scale:.3f}" if np.isfinite(m) else "n/a"
                if ref and p in paper:
                    cell += f" [{paper[p][ref][i]}]"
                cells.append(cell)
        t.add(label, *cells)
    t.write(out, "tab_flnofl_real")
    plt = _plt()
    fig, axes = plt.subplots(1, len(s.presets), figsize=(6 * len(s.presets), 4),
                             constrained_layout=True, squeeze=False)
    for ax, p in zip(axes[0], s.presets):
        for mode, ls in (("fl", "-"), ("local", "--")):
            c = _smooth(curves[(p, mode)].mean(axis=0))  # rounds x MGs, mean over seeds
            for j in range(c.shape[1]):
                ax.plot(c[:, j], ls, lw=1, color=f"C{j}",
                        label=f"MG{j + 1} {'BR-FedMAPPO' if mode == 'fl' else 'Non-FL'}")
        k = s.config(p, 0).env.get("k_steps", 48)
        for b, v in res[p]["baselines"].items():
            ax.axhline(v * k, color="grey", lw=0.8, ls=":")
            ax.annotate(b, (0, v * k), fontsize=7, color="grey")
        ax.set_title(f"fig:detrate_quality — {p}\ntraining episodes ({SMOOTH}-round mean); "
                     "baselines: held-out evaluation, seed 0", fontsize=9)
        ax.set_xlabel("round")
        ax.set_ylabel("episodic reward")
        ax.legend(fontsize=6, ncol=2)
    fig.savefig(out / "fig_detrate_quality.png", dpi=110)
    plt.close(fig)
    return res


# --------------------------------------------------------------------------- aggregation
def aggregation(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    t = Table("tab:agg — aggregation rules (ours: mean ± std over seeds of the mean episodic "
              "reward, stealthy burst recall %, detection quality; paper in brackets)",
              ["rule"] + [f"{p} {k}" for p in s.presets
                          for k in ("reward", "recall %", "eta_q")])
    conf: dict = {}
    for p in s.presets:
        res[p] = {}
        for rule in RULES:
            runs = [store.run(s.config(p, seed, aggregator=rule)) for seed in range(s.seeds)]
            tr = [store.evaluation(r, episodes=s.episodes)["policies"]["trained"] for r in runs]
            k = s.config(p, 0).env.get("k_steps", 48)
            res[p][rule] = {"episodic_reward": mean_std(x["mean_reward"] * k for x in tr),
                            "stealthy_burst_recall": mean_std(x["stealthy_burst_recall"]
                                                              for x in tr),
                            "step_recall": mean_std(x["step_recall"] for x in tr),
                            "eta_q": mean_std(x["eta_q"] for x in tr),
                            "mean_fpr": mean_std(x["mean_fpr"] for x in tr)}
            conf[(p, rule)] = {a: {q: float(np.mean([x["per_mg"][a]["confusion"][q]
                                                     for x in tr]))
                                   for q in ("tp", "fp", "fn", "tn")}
                               for a in tr[0]["per_mg"]}
            res[p][rule]["confusion"] = conf[(p, rule)]
    for rule in RULES:
        cells = []
        for p in s.presets:
            pr = PAPER["agg"].get(p, {}).get(rule)
            r = res[p][rule]
            m, sd = r["episodic_reward"]
            cells.append(f"{m:.1f} ± {sd:.1f}" + (f" [{pr[0]}]" if pr else ""))
            m, sd = r["stealthy_burst_recall"]
            cells.append(f"{100 * m:.1f} ± {100 * sd:.1f}" + (f" [{pr[1]}]" if pr else ""))
            m, sd = r["eta_q"]
            cells.append(f"{m:.3f} ± {sd:.3f}" + (f" [{pr[2]}]" if pr else ""))
        t.add(rule, *cells)
    t.write(out, "tab_agg")
    plt = _plt()
    mgs = list(next(iter(conf.values())))
    fig, axes = plt.subplots(len(s.presets), len(mgs), figsize=(3.2 * len(mgs),
                                                                3 * len(s.presets)),
                             constrained_layout=True, squeeze=False)
    for i, p in enumerate(s.presets):
        for j, a in enumerate(mgs):
            ax = axes[i][j]
            x = np.arange(len(RULES))
            for q, (name, col) in enumerate((("tp", "tab:green"), ("fp", "tab:red"),
                                             ("fn", "tab:orange"), ("tn", "tab:blue"))):
                ax.bar(x + 0.2 * (q - 1.5), [conf[(p, r)][a][name] for r in RULES], 0.2,
                       color=col, label=name.upper())
            ax.set_xticks(x, [r.replace("_", "\n") for r in RULES], fontsize=6)
            ax.set_title(f"{p} {a}", fontsize=8)
            ax.set_yscale("log")
            if i == 0 and j == 0:
                ax.legend(fontsize=6)
    fig.suptitle("fig:confusion — per-MG confusion counts per rule (mean over seeds, "
                 f"{s.episodes} held-out episodes)")
    fig.savefig(out / "fig_confusion.png", dpi=110)
    plt.close(fig)
    return res


# --------------------------------------------------------------------------- byzantine
def byzantine(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    probe = {"aggregation": AggregationProbe}
    dev = Table("fig:bzt (a) — each attack's L2 deviation from the honest mean over the mean "
                "honest update norm, on real PPO encoder updates (mean ± std over seeds of "
                "the per-run mean over rounds; paper in brackets)",
                ["attack"] + list(s.presets))
    red = Table("fig:bzt (b) — each rule's aggregation-error reduction against FedAvg, "
                "1 - err_rule / err_fedavg on the same uploads (%, mean ± std over seeds)",
                ["preset / attack"] + list(RULES), digits=1)
    eff = Table("fig:bzt (c) — one scaled-attack Byzantine client during training: the "
                "trained defender's mean step reward and stealthy burst recall (honest MGs) "
                "without / with it, per rule", ["rule"] + [f"{p} {k}" for p in s.presets
                                                           for k in ("reward clean",
                                                                     "reward attacked",
                                                                     "recall clean",
                                                                     "recall attacked")])
    for p in s.presets:
        res[p] = {"deviation": {}, "reduction": {}, "effect": {}}
        for a in ATTACKS:
            runs = [store.run(_attack_config(s, p, seed, a), recorders=probe)
                    for seed in range(s.seeds)]
            rows = [r.extra("aggregation") for r in runs]
            if not all(rows):
                raise RuntimeError(f"{p} {a}: a run trained without the aggregation probe; "
                                   "delete it to retrain with the probe")
            res[p]["deviation"][a] = mean_std(np.mean([x["deviation"][0] for x in rr])
                                              for rr in rows)
            res[p]["reduction"][a] = {
                rule: mean_std(100.0 * (1.0 - np.mean([x["error"][rule] for x in rr])
                                        / max(np.mean([x["error"]["fedavg"] for x in rr]),
                                              1e-30)) for rr in rows)
                for rule in RULES}
            res[p]["seconds"] = {rule: float(np.median([x["seconds"][rule] for rr in rows
                                                        for x in rr])) for rule in RULES}
        for rule in RULES:
            clean = [store.evaluation(store.run(s.config(p, seed, aggregator=rule)),
                                      episodes=s.episodes)["policies"]["trained"]
                     for seed in range(s.seeds)]
            hit = [store.evaluation(store.run(s.config(p, seed, aggregator=rule, byzantine=1,
                                                       byz_attack="scaled")),
                                    episodes=s.episodes)["policies"]["trained"]
                   for seed in range(s.seeds)]

            def honest(evs, key):
                names = list(evs[0]["per_mg"])[:-1]      # the last MG is the attacker
                return mean_std(np.mean([e["per_mg"][n][key] for n in names]) for e in evs)
            res[p]["effect"][rule] = {"reward_clean": honest(clean, "mean_reward"),
                                      "reward_attacked": honest(hit, "mean_reward"),
                                      "recall_clean": honest(clean, "stealthy_burst_recall"),
                                      "recall_attacked": honest(hit, "stealthy_burst_recall")}
    for a in ATTACKS:
        dev.add(a, *[f"{res[p]['deviation'][a][0]:.2f} ± {res[p]['deviation'][a][1]:.2f} "
                     f"[{PAPER['bzt']['deviation'][a]}]" for p in s.presets])
    for p in s.presets:
        for a in ATTACKS:
            red.add(f"{p} {a}", *[res[p]["reduction"][a][r] for r in RULES])
    for rule in RULES:
        eff.add(rule, *[res[p]["effect"][rule][k] for p in s.presets
                        for k in ("reward_clean", "reward_attacked", "recall_clean",
                                  "recall_attacked")])
    dev.write(out, "fig_bzt_deviation")
    red.write(out, "fig_bzt_reduction")
    eff.write(out, "fig_bzt_effect")
    plt = _plt()
    fig, axes = plt.subplots(1, 2 * len(s.presets), figsize=(6 * len(s.presets), 3.8),
                             constrained_layout=True, squeeze=False)
    for i, p in enumerate(s.presets):
        ax = axes[0][2 * i]
        m = [res[p]["deviation"][a][0] for a in ATTACKS]
        ax.bar(ATTACKS, m, color="tab:red", label="ours")
        ax.plot(ATTACKS, [PAPER["bzt"]["deviation"][a] for a in ATTACKS], "k_", ms=20,
                label="paper")
        ax.set_yscale("log")
        ax.set_title(f"{p}: deviation / honest norm", fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
        ax.legend(fontsize=7)
        ax = axes[0][2 * i + 1]
        x = np.arange(len(ATTACKS))
        for k, rule in enumerate(RULES):
            ax.bar(x + 0.16 * (k - 2), [res[p]["reduction"][a][rule][0] for a in ATTACKS],
                   0.16, label=rule)
        ax.axhline(PAPER["bzt"]["reward_weighted_error_reduction_pct"], color="k", lw=0.8,
                   ls=":")
        ax.set_xticks(x, ATTACKS, fontsize=7)
        ax.set_title(f"{p}: error reduction vs FedAvg (%)", fontsize=9)
        ax.legend(fontsize=6)
    fig.savefig(out / "fig_bzt.png", dpi=110)
    plt.close(fig)
    return res


# --------------------------------------------------------------------------- islanding
def islanding(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    keys = (("events", "closed events"), ("open_events", "events open at the end"),
            ("attack_triggered_fraction", "attack-triggered fraction (%)"),
            ("mean_duration", "mean duration (steps)"),
            ("median_duration", "median duration (steps)"),
            ("shed_energy_mwh", "shed energy (MWh)"),
            ("neighbour_co_island_rate", "neighbour co-island rate (%)"),
            ("neighbour_vm_min", "neighbour V min (p.u.)"),
            ("neighbour_cost_shift", "mean neighbour cost shift ($/h)"))
    paper_keys = {"events": "events", "attack_triggered_fraction": "attack_triggered_pct",
                  "mean_duration": "mean_duration", "median_duration": "median_duration",
                  "shed_energy_mwh": "shed_mwh",
                  "neighbour_co_island_rate": "neighbour_co_island_pct",
                  "neighbour_vm_min": "neighbour_vm_min",
                  "neighbour_cost_shift": "neighbour_cost_shift"}
    t = Table(f"tab:island_real — islanding over {s.episodes} held-out episodes per seed "
              "(mean ± std over seeds; the paper's 118-bus run in brackets, its episode count "
              "unstated)", ["statistic"] + [f"{p} {m}" for p in s.presets
                                             for m in ("Non-FL", "FL")])
    imp = Table("tab:fl_improvements — FL relative to Non-FL per MG (ours: mean over seeds; "
                "paper in brackets)", ["metric"] + [f"{p} {a}" for p in s.presets
                                                     for a in ("MG1", "MG2", "MG3", "MG4")],
                digits=2)
    for p in s.presets:
        res[p] = {}
        evs = {m: [store.evaluation(store.run(s.config(p, seed, mode=m)),
                                    episodes=s.episodes)["policies"]["trained"]
                   for seed in range(s.seeds)] for m in ("local", "fl")}
        for m in ("local", "fl"):
            res[p][m] = {k: mean_std(e["islanding"].get(k) for e in evs[m]) for k, _ in keys}
        per = {}
        names = list(evs["fl"][0]["per_mg"])
        for a in names:
            fl = [e["per_mg"][a] for e in evs["fl"]]
            lo = [e["per_mg"][a] for e in evs["local"]]
            c_fl, c_lo = np.mean([x["mean_cost"] for x in fl]), np.mean([x["mean_cost"]
                                                                         for x in lo])
            k_h = s.config(p, 0).env.get("k_steps", 48)
            dt = 24.0 / k_h
            # shed: the mean shed power over the episode, MW (shed_mwh is per episode)
            sh = (np.mean([x["shed_mwh"] for x in fl]) - np.mean([x["shed_mwh"] for x in lo])) \
                / (k_h * dt)
            i_fl = np.mean([x["islanded_fraction"] for x in fl])
            i_lo = np.mean([x["islanded_fraction"] for x in lo])
            r_fl = np.mean([x["step_recall"] for x in fl])
            r_lo = np.mean([x["step_recall"] for x in lo])
            per[a] = {"delta_cost_pct": 100.0 * (c_fl - c_lo) / c_lo if c_lo else float("nan"),
                      "delta_shed_mw": float(sh),
                      "delta_alpha_iso_pct": 100.0 * (i_fl - i_lo) / i_lo if i_lo
                      else float("nan"),
                      "recall_improvement_pct": 100.0 * (r_fl - r_lo) / r_lo if r_lo
                      else float("nan")}
        res[p]["fl_improvements"] = per
    for k, label in keys:
        cells = []
        for p in s.presets:
            for i, m in enumerate(("local", "fl")):
                mm, sd = res[p][m][k]
                scale = 100.0 if k in ("attack_triggered_fraction",
                                       "neighbour_co_island_rate") else 1.0
                cell = f"{mm * scale:.3f} ± {sd * scale:.3f}" if np.isfinite(mm) else "n/a"
                pk = paper_keys.get(k)
                if p == "ieee118" and pk and PAPER["island"][pk][i] is not None:
                    cell += f" [{PAPER['island'][pk][i]}]"
                cells.append(cell)
        t.add(label, *cells)
    for k, label in (("delta_cost_pct", "ΔC (%)"), ("delta_shed_mw", "ΔP_shed (MW)"),
                     ("delta_alpha_iso_pct", "Δα_iso (%)"),
                     ("recall_improvement_pct", "recall improvement (%)")):
        cells = []
        for p in s.presets:
            names = list(res[p]["fl_improvements"])
            for j in range(4):
                v = res[p]["fl_improvements"][names[j]][k] if j < len(names) else float("nan")
                ref = PAPER["fl_improvements"].get(p, {}).get(k)
                cells.append(f"{v:.2f}" + (f" [{ref[j]}]" if ref else ""))
        imp.add(label, *cells)
    t.write(out, "tab_island_real")
    imp.write(out, "tab_fl_improvements")
    return res


# --------------------------------------------------------------------------- detection
def detection(store: RunStore, s: Settings, out: Path) -> dict:
    keys = ("precision", "mean_fpr", "stealthy_step_recall", "stealthy_burst_recall",
            "sparse_step_recall", "sparse_burst_recall")
    res: dict = {}
    t = Table("FDI-detection performance of the trained FL defender per MG (mean ± std over "
              "seeds; paper in brackets where it reports per MG)",
              ["preset / MG"] + list(keys))
    for p in s.presets:
        evs = [store.evaluation(store.run(s.config(p, seed)), episodes=s.episodes)
               ["policies"]["trained"] for seed in range(s.seeds)]
        names = list(evs[0]["per_mg"])
        res[p] = {}
        for j, a in enumerate(names + ["mean"]):
            src = [e["per_mg"][a] if a != "mean" else e for e in evs]
            res[p][a] = {k: mean_std(x[k] for x in src) for k in keys}
            ref = PAPER["detection"].get(p, {})
            cells = []
            for k in keys:
                m, sd = res[p][a][k]
                cell = f"{m:.3f} ± {sd:.3f}"
                r = ref.get(k)
                if isinstance(r, tuple) and a != "mean":
                    cell += f" [{r[j]}]"
                elif isinstance(r, float) and a == "mean":
                    cell += f" [{r}]"
                cells.append(cell)
            t.add(f"{p} {a}", *cells)
    t.write(out, "tab_detection")
    res["knowledge"] = _knowledge_table(store, s, out)
    return res


KNOWLEDGE = ("base", "lag:4", "lag:1", "exact")


def _knowledge_table(store: RunStore, s: Settings, out: Path) -> dict:
    """Beyond the paper: the trained FL defender against attackers that know more of the
    network (the base topology, the D-FACTS configuration of 4 or 1 steps ago, the present
    one), with the chi-squared test's certified per-step detection probability of the
    stealthy steps under the MTD the defender chose (``certified_pd``: the exact law of
    the residual; the audit's number, step by step)."""
    keys = ("stealthy_step_recall", "stealthy_burst_recall", "certified_pd", "mean_reward")
    t = Table("Attacker knowledge against the trained FL defender (mean ± std over seeds)",
              ["preset / knowledge"] + list(keys))
    res: dict = {}
    for p in s.presets:
        res[p] = {}
        for kn in KNOWLEDGE:
            evs = [store.evaluation(store.run(s.config(p, seed)), episodes=s.episodes,
                                    env_overrides=None if kn == "base" else {"knowledge": kn})
                   ["policies"]["trained"] for seed in range(s.seeds)]
            res[p][kn] = {k: mean_std(e[k] for e in evs) for k in keys}
            t.add(f"{p} {kn}", *(f"{res[p][kn][k][0]:.3f} ± {res[p][kn][k][1]:.3f}"
                                 for k in keys))
    t.write(out, "tab_knowledge")
    return res


# --------------------------------------------------------------------------- sensitivity
def _detector_tau(v: int):
    from fedrl.env.config import default_detector
    d = default_detector()
    return replace(d, tau_vote=v)


def sensitivity_factors(preset: str) -> list[tuple[str, str, list[tuple[str, dict, bool]]]]:
    """The eight factors: (name, kind, [(level label, change, recalibrate)]). ``env``
    factors re-evaluate the trained defender in a changed environment; ``train`` factors
    retrain it."""
    from gridopt.microgrid import preset as cluster_preset
    base_tau = cluster_preset(preset).attack_tau
    return [
        ("vote threshold tau_vote (2)", "env",
         [("1", {"detector": _detector_tau(1)}, False),
          ("3", {"detector": _detector_tau(3)}, False)]),
        (f"attack stealthiness tau ({base_tau:g})", "env",
         [(f"{base_tau / 2:g}", {"attack_tau": base_tau / 2}, False),
          (f"{base_tau * 2:g}", {"attack_tau": base_tau * 2}, False)]),
        ("meter accuracy (1 %)", "env",
         [("0.5 %", {"meter_accuracy": 0.005}, True), ("2 %", {"meter_accuracy": 0.02}, True)]),
        ("attack probability p_atk (0.45)", "env",
         [("0.2", {"p_atk": 0.2}, False), ("0.7", {"p_atk": 0.7}, False)]),
        ("islanding threshold tau_iso (0.5)", "env",
         [("0.3", {"tau_iso": 0.3}, False), ("0.7", {"tau_iso": 0.7}, False)]),
        ("minimum islanding T_iso_min (4)", "env",
         [("2", {"t_iso_min": 2}, False), ("8", {"t_iso_min": 8}, False)]),
        ("trim ratio beta (0.25)", "train", [("0.1", {"beta": 0.1}, False),
                                             ("0.45", {"beta": 0.45}, False)]),
        ("DP noise sigma_DP (0)", "train", [("0.01", {"dp_sigma": 0.01}, False),
                                            ("0.05", {"dp_sigma": 0.05}, False)]),
    ]


def sensitivity(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    t = Table("fig:tornado — detection quality eta_q and stealthy burst recall of the trained "
              "FL defender at each factor's low / high level (mean over seeds), and the "
              "relative range (max - min) / base", ["preset / factor", "low", "high",
                                                    "eta_q low", "eta_q high",
                                                    "eta_q range %", "recall low",
                                                    "recall high", "recall range %"],
              digits=3)
    for p in s.presets:
        base_runs = [store.run(s.config(p, seed)) for seed in range(s.seeds)]
        base = [store.evaluation(r, episodes=s.episodes)["policies"]["trained"]
                for r in base_runs]
        b_q = float(np.mean([x["eta_q"] for x in base]))
        b_r = float(np.mean([x["stealthy_burst_recall"] for x in base]))
        res[p] = {"base": {"eta_q": b_q, "stealthy_burst_recall": b_r}, "factors": {}}
        for name, kind, levels in sensitivity_factors(p):
            vals = []
            for label, change, recal in levels:
                evs = []
                for seed, r in enumerate(base_runs):
                    if kind == "env":
                        ev = store.evaluation(r, episodes=s.episodes, env_overrides=change,
                                              recalibrate=recal)
                    else:
                        ev = store.evaluation(store.run(s.config(p, seed, **change)),
                                              episodes=s.episodes)
                    evs.append(ev["policies"]["trained"])
                vals.append((label, float(np.mean([x["eta_q"] for x in evs])),
                             float(np.mean([x["stealthy_burst_recall"] for x in evs]))))
            qs = [b_q] + [v[1] for v in vals]
            rs = [b_r] + [v[2] for v in vals]
            rq = 100.0 * (max(qs) - min(qs)) / max(abs(b_q), 1e-12)
            rr = 100.0 * (max(rs) - min(rs)) / max(abs(b_r), 1e-12)
            res[p]["factors"][name] = {"levels": vals, "eta_q_range_pct": rq,
                                       "recall_range_pct": rr}
            t.add(f"{p} {name}", vals[0][0], vals[1][0], vals[0][1], vals[1][1], rq,
                  vals[0][2], vals[1][2], rr)
    t.write(out, "fig_tornado")
    plot_tornado(res, out / "fig_tornado.png")
    return res


def plot_tornado(res: dict, path: Path) -> dict[str, list[tuple[str, str, float, str]]]:
    """Draw ``fig:tornado`` from the sensitivity study's result (``result.json``'s
    ``result``): one panel per preset, a bar per factor from the base eta_q to each level's,
    widest range on top, each level named at its bar's outer end (one label when both levels
    lie on one side). Returns the labels placed, ``(factor, text, x, align)`` per preset."""
    plt = _plt()
    placed: dict[str, list[tuple[str, str, float, str]]] = {}
    presets = list(res)
    fig, axes = plt.subplots(1, len(presets), figsize=(7 * len(presets), 4.5),
                             constrained_layout=True, squeeze=False)
    for ax, p in zip(axes[0], presets):
        f = res[p]["factors"]
        order = sorted(f, key=lambda k: f[k]["eta_q_range_pct"])
        b = res[p]["base"]["eta_q"]
        placed[p] = []
        for y, k in enumerate(order):
            (l_lo, lo, _), (l_hi, hi, _) = f[k]["levels"]
            ax.barh(y, lo - b, left=b, color="tab:blue", alpha=0.7)
            ax.barh(y, hi - b, left=b, color="tab:red", alpha=0.7)
            inert = lo == hi == b
            if inert or (lo - b) * (hi - b) > 0:     # one side (or none): one label, far end
                far = max(lo, hi, key=lambda q: abs(q - b))
                marks = [(f"{l_lo} / {l_hi}" + (" (both = base)" if inert else ""), far,
                          far < b)]
            else:      # one each side; a level equal to the base faces away from the other
                marks = [(lab + (" (= base)" if q == b else ""), q, q < b or (q == b and o > b))
                         for lab, q, o in ((l_lo, lo, hi), (l_hi, hi, lo))]
            for text, q, left in marks:
                ha = "right" if left else "left"
                ax.annotate(f" {text} ", (q, y), fontsize=6, va="center", ha=ha)
                placed[p].append((k, text, q, ha))
        ax.axvline(b, color="k", lw=0.8)
        ax.margins(x=0.2)
        ax.set_yticks(range(len(order)), order, fontsize=7)
        ax.set_xlabel("detection quality eta_q (blue: low level, red: high)")
        ax.set_title(f"fig:tornado — {p}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return placed


# --------------------------------------------------------------------------- privacy
def privacy(store: RunStore, s: Settings, out: Path) -> dict:
    res: dict = {}
    t = Table("privacy-utility — reward and recall against sigma_DP and the epsilon spent "
              "(delta 1e-5, C = 0.5, all rounds; mean ± std over seeds)",
              ["preset / sigma_DP", "epsilon", "mean step reward", "stealthy burst recall",
               "eta_q"])
    for p in s.presets:
        res[p] = {}
        for sig in DP_SIGMAS:
            runs = [store.run(s.config(p, seed, dp_sigma=sig)) for seed in range(s.seeds)]
            tr = [store.evaluation(r, episodes=s.episodes)["policies"]["trained"]
                  for r in runs]
            eps = [r.metrics[-1].get("epsilon") for r in runs]
            res[p][sig] = {"epsilon": mean_std(e if e is not None else float("inf")
                                               for e in eps) if sig > 0 else (0.0, 0.0),
                           "mean_reward": mean_std(x["mean_reward"] for x in tr),
                           "stealthy_burst_recall": mean_std(x["stealthy_burst_recall"]
                                                             for x in tr),
                           "eta_q": mean_std(x["eta_q"] for x in tr)}
            r = res[p][sig]
            t.add(f"{p} {sig:g}", "∞ (no DP)" if sig == 0 else r["epsilon"], r["mean_reward"],
                  r["stealthy_burst_recall"], r["eta_q"])
    t.write(out, "tab_privacy")
    cost = _server_costs(store, s)
    res["server_cost_ms"] = cost
    c = Table("per-round server cost (ms, median of 50): DP clip+noise of one upload, each "
              "rule over four uploads, at the encoder's dimension", ["operation", "ms"])
    for k, v in cost.items():
        c.add(k, v)
    c.write(out, "tab_overhead")
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for p in s.presets:
        xs = [res[p][x]["epsilon"][0] for x in DP_SIGMAS if x > 0]
        axes[0].plot(xs, [res[p][x]["mean_reward"][0] for x in DP_SIGMAS if x > 0], "o-",
                     label=p)
        axes[0].axhline(res[p][0.0]["mean_reward"][0], ls=":", lw=0.8)
        axes[1].plot(xs, [res[p][x]["stealthy_burst_recall"][0] for x in DP_SIGMAS if x > 0],
                     "o-", label=p)
        axes[1].axhline(res[p][0.0]["stealthy_burst_recall"][0], ls=":", lw=0.8)
    for ax, lab in zip(axes, ("mean step reward", "stealthy burst recall")):
        ax.set_xscale("log")
        ax.set_xlabel("epsilon (delta = 1e-5); dotted: no DP")
        ax.set_ylabel(lab)
        ax.legend(fontsize=8)
    fig.savefig(out / "fig_privacy.png", dpi=110)
    plt.close(fig)
    return res


def _server_costs(store: RunStore, s: Settings) -> dict:
    from fedrl.agent.networks import encoder_vector
    from fedrl.federation.aggregation import ClientReport
    from fedrl.federation.privacy import privatize
    from fedrl.train.evaluate import TrainedPolicy

    pol = TrainedPolicy.from_final(store.run(s.config(s.presets[0], 0)).final)
    d = encoder_vector(pol.models[0]).size
    rng = np.random.default_rng(0)
    ups = rng.normal(size=(4, d)).astype(np.float32) * 1e-3
    reps = [ClientReport(reward=1.0, quality=0.7, n_samples=288.0) for _ in range(4)]

    def med(fn: Callable[[], object]) -> float:
        ts = []
        for _ in range(50):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(ts))
    out = {f"dp clip+noise (d = {d})": med(lambda: privatize(ups[0], 0.5, 0.01, rng))}
    for r in RULES:
        rule = make_aggregator(r, **RULE_PARAMS.get(r, {}))
        out[r] = med(lambda rule=rule: rule(ups, reps))
    return out


# --------------------------------------------------------------------------- entry
RUNNERS = {"fl-vs-local": fl_vs_local, "aggregation": aggregation, "byzantine": byzantine,
           "islanding": islanding, "detection": detection, "sensitivity": sensitivity,
           "privacy": privacy}


def run_study(name: str, store: RunStore, s: Settings, out: str | Path, *,
              started: float | None = None) -> dict:
    """Run study ``name`` (one of :data:`STUDIES`) and write ``out/<name>/``.

    ``started`` is the ``time.perf_counter()`` reading at which the caller began the study
    when it trained the runs first (``brfed study --jobs N``), so that ``wall_s`` is the whole
    study's time and not only the evaluations'.
    """
    if name not in RUNNERS:
        raise ValueError(f"unknown study {name!r}; known: {', '.join(STUDIES)}")
    folder = Path(out) / name
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter() if started is None else started
    res = RUNNERS[name](store, s, folder)
    wall = time.perf_counter() - t0
    payload = {"study": name, "settings": {"presets": list(s.presets), "seeds": s.seeds,
                                           "rounds": s.rounds, "episodes": s.episodes,
                                           "transfer_rounds": s.transfer_rounds,
                                           "transfer_init": s.transfer_init,
                                           "env": s.env or {}},
               "wall_s": wall, "result": _jsonable(res),
               "samples": _jsonable(seed_samples(res) or {})}
    (folder / "result.json").write_text(json.dumps(payload, indent=2, default=float))
    return payload


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x
