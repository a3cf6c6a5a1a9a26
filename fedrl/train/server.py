"""The server's side of a federation round, one implementation for every engine.

The in-process :class:`~fedrl.train.loop.Trainer` and the Flower strategy
(:mod:`fedrl.flower.server`) both hand a round's uploads to :meth:`Server.federate`, which

1. lets the simulated Byzantine clients of the configuration (:mod:`fedrl.federation.byzantine`,
   the last ``byzantine`` microgrids) replace their uploads, as the omniscient attacker of the
   literature who sees every honest upload of the round;
2. aggregates with ``make_aggregator(rule)`` (every rule; malformed uploads -- NaN, wrong shape
   -- are rejected there, named in ``rejected``, and the round goes on with the others);
3. applies ``Phi^{r+1} = Phi^r + update`` and advances the DP accountant.

It also holds what the server publishes at the start of a round under scheduled ties
(:func:`tie_schedule`) and builds the metrics row (:func:`server_row`, :func:`merge_row`): the
server knows the aggregation, the claimed reports and who was absent; each client knows its own
detection metrics and PPO statistics; the row of the run folder is their merge, the same in
both engines.

numpy only: no torch, no client state.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fedrl.federation.aggregation import AggregationError, ClientReport, make_aggregator
from fedrl.federation.byzantine import ByzantineClient, ByzantineSchedule
from fedrl.federation.privacy import PrivacyAccountant
from fedrl.train.config import TrainConfig
from fedrl.train.seeds import STREAM_SERVER, STREAM_TIES, seed

TIMING = ("wall_s", "env_s", "learn_s", "env_steps_per_s")


@dataclass
class Upload:
    """What one client sends in a round: its flattened encoder update (``float32``, as received:
    an engine over a network may receive a malformed one) and its three claims."""

    client: int                 # the microgrid's 0-based index in the cluster
    name: str
    update: object
    report: ClientReport


def _plain(obj):
    """JSON-ready copy of a diagnostics value (numpy scalars and arrays to Python)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def serialize_upload(update: np.ndarray, report: ClientReport) -> bytes:
    """What a client sends, as bytes: the flat float32 encoder update and its three scalars."""
    head = np.array([report.reward, report.quality, report.n_samples], np.float64)
    return np.asarray(update, np.float32).tobytes() + head.tobytes()


def byzantine_schedule(cfg: TrainConfig) -> ByzantineSchedule:
    """The configuration's attackers: the last ``cfg.byzantine`` microgrids."""
    n = len(cfg.client_names())
    return ByzantineSchedule([ByzantineClient(i, cfg.byz_attack, cfg.byz_start)
                              for i in range(n - cfg.byzantine, n)])


def make_rule(cfg: TrainConfig):
    """``make_aggregator`` of the configuration's rule with its parameters."""
    params = {"trimmed_mean": {"beta": cfg.beta}, "reward_weighted": {"beta": cfg.beta},
              "krum": {"f": cfg.krum_f}}.get(cfg.aggregator, {})
    return make_aggregator(cfg.aggregator, **params)


def _well_formed(update: object, d: int) -> bool:
    return isinstance(update, np.ndarray) and update.ndim == 1 and update.shape[0] == d \
        and update.dtype.kind == "f"


def _norm(update: object) -> float:
    """The L2 norm of an upload in its own precision (NaN for one that is not numbers)."""
    try:
        return float(np.linalg.norm(np.asarray(update).astype(float, copy=False)
                                    if np.asarray(update).dtype.kind in "biu" else update))
    except (TypeError, ValueError):
        return float("nan")


class Server:
    """The global encoder ``Phi^r``, the rule, the simulated attackers and the accountant."""

    def __init__(self, cfg: TrainConfig, global_vec: np.ndarray) -> None:
        self.cfg = cfg
        self.global_vec = np.asarray(global_vec, np.float32).copy()
        self.aggregate = make_rule(cfg)
        self.byzantine = byzantine_schedule(cfg)
        self.accountant = PrivacyAccountant() if cfg.dp_sigma > 0 else None
        self.last_uploads: list[bytes] = []

    def federate(self, r: int, uploads: Sequence[Upload],
                 absent: Mapping[str, str] | None = None) -> dict:
        """Round ``r``'s server work on the uploads that arrived (in the clients' order);
        ``absent`` names the clients that sent nothing and why. Returns the aggregation
        diagnostics of the metrics row (``weights``, ``excluded`` and ``rejected`` by position
        in ``clients``)."""
        cfg = self.cfg
        rng = np.random.default_rng(seed(cfg.seed, STREAM_SERVER, r))
        rows = [u.update for u in uploads]
        reports = [u.report for u in uploads]
        well = [i for i, u in enumerate(rows) if _well_formed(u, self.global_vec.size)]
        byz: list[int] = []
        if well:
            # the attackers among the well-formed uploads (a malformed one is the rule's to
            # reject), by their position among them
            pos = {uploads[i].client: p for p, i in enumerate(well)}
            attackers = ByzantineSchedule([dataclasses.replace(b, client=pos[b.client])
                                           for b in self.byzantine.clients if b.client in pos])
            stack = np.stack([rows[i] for i in well])
            stack, reps, hit = attackers.apply(stack, [reports[i] for i in well], r, rng)
            for p, i in enumerate(well):
                rows[i], reports[i] = stack[p], reps[p]
            byz = [uploads[well[p]].client for p in hit]
        updates = np.stack(rows) if len(well) == len(rows) and rows else rows
        self.last_uploads = [serialize_upload(rows[i], reports[i]) for i in well]
        info = {"rule": cfg.aggregator, "clients": [u.name for u in uploads],
                "absent": dict(absent or {})}
        try:
            update, diag = self.aggregate(updates, reports)
        except AggregationError as exc:          # too few usable uploads: Phi stays
            update, diag = None, {"weights": [0.0] * len(rows), "error": str(exc)}
        if update is not None:
            self.global_vec = (self.global_vec.astype(np.float64) + update).astype(np.float32)
        if self.accountant is not None:          # the clients released their noisy updates
            self.accountant.step(cfg.dp_sigma, cfg.dp_clip)
        info.update({"weights": [float(w) for w in diag["weights"]],
                     "excluded": [int(i) for i in diag.get("excluded", [])],
                     "rejected": _plain(diag.get("rejected", [])),
                     "byzantine": [int(b) for b in byz],
                     "update_norm": float(np.linalg.norm(update)) if update is not None else 0.0,
                     "upload_norms": [_norm(u) for u in updates],
                     "reports": [{"reward": float(p.reward), "quality": float(p.quality),
                                  "n_samples": float(p.n_samples)} for p in reports]})
        info["n_rejected"] = len(info["rejected"])
        info["n_absent"] = len(info["absent"])
        if "error" in diag:
            info["error"] = diag["error"]
        return info

    def epsilon(self) -> float | None:
        return self.accountant.epsilon(self.cfg.dp_delta) if self.accountant else None

    def state_dict(self) -> dict:
        return {"global": self.global_vec.copy(),
                "accountant": None if self.accountant is None else self.accountant.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.global_vec = np.asarray(state["global"], np.float32).copy()
        if state.get("accountant") is not None and self.accountant is not None:
            self.accountant.load_state_dict(state["accountant"])


def tie_schedule(cfg: TrainConfig, r: int) -> np.ndarray:
    """The exchange schedule published at the start of round ``r`` (``ties="scheduled"``):
    ``[i, j, k]`` is what MG ``i`` asks to export to MG ``j`` at step ``k`` of every episode of
    the round, as a fraction of the tie capacity. Quasi-static: one level per block of
    ``cfg.tie_block`` steps, drawn uniformly in ``[-tie_scale, tie_scale]`` from the round's
    own stream, so any engine publishes the same schedule."""
    n, k = len(cfg.client_names()), cfg.k_steps()
    rng = np.random.default_rng(seed(cfg.seed, STREAM_TIES, r))
    blocks = -(-k // cfg.tie_block)
    levels = rng.uniform(-cfg.tie_scale, cfg.tie_scale, size=(n, n, blocks))
    out = np.repeat(levels, cfg.tie_block, axis=2)[:, :, :k]
    out[np.arange(n), np.arange(n)] = 0.0
    return out


def server_row(r: int, agg: dict, epsilon: float | None, timing: Mapping[str, float]) -> dict:
    """What the server knows of round ``r``: the aggregation, epsilon and its timing."""
    return {"round": r, "aggregation": agg, "epsilon": epsilon, **timing}


def merge_row(row: dict, per: Mapping[str, dict], ppo_stats: Mapping[str, dict],
              timing: Mapping[str, float] | None = None) -> dict:
    """The run folder's metrics row: the server's ``row`` with every reporting client's own
    metrics ``per[name]`` and PPO statistics, their mean over the MGs, each client's
    aggregation weight and exclusion (``timing`` replaces the row's)."""
    agg = row.get("aggregation") or {}
    first = next(iter(per.values()), {})
    keys = [k for k, v in first.items() if isinstance(v, float)]
    mean = {k: float(np.nanmean([p[k] for p in per.values()])) for k in keys}
    # counts (tp/fp/fn/tn, islanding events) are summed over the MGs, not averaged
    counts = [k for k, v in first.items() if isinstance(v, int) and not isinstance(v, bool)]
    mean.update({k: int(sum(p[k] for p in per.values())) for k in counts})
    if "fpr" in mean:
        mean["mean_fpr"] = mean["fpr"]
    order = list(agg.get("clients", per))
    clients = {}
    for name, p in per.items():
        clients[name] = dict(p)
        clients[name]["ppo"] = ppo_stats.get(name, {})
        if agg and name in order:
            i = order.index(name)
            clients[name]["weight"] = agg["weights"][i]
            clients[name]["excluded"] = i in agg["excluded"]
    out = {"round": row["round"], "mean_reward": mean.get("episodic_reward"),
           "mean_step_reward": mean.get("step_reward"), "mean": mean, "clients": clients,
           "aggregation": agg, "epsilon": row.get("epsilon")}
    out.update({k: row[k] for k in TIMING if k in row} if timing is None else timing)
    return out
