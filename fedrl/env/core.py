"""The PettingZoo environment the defender trains in: a cluster of microgrids under FDI attack.

``make_env(preset="ieee30", seed=0, **overrides)`` returns a :class:`MicrogridClusterEnv`, a
PettingZoo ``ParallelEnv`` with agents ``mg_1 ... mg_M``. Each agent acts with
``[dx (|L_D|), p_bes (|B|) MW, p_tie (|N_i|) MW, alpha_iso]`` (``eq:action``, in physical units,
out-of-range values clipped and reported) and observes the fixed-length features of
:mod:`fedrl.env.features`. One step, per microgrid:

1. attack bursts of this step are known (drawn at the end of the previous step, so that an
   oracle baseline can look ahead: :meth:`MicrogridClusterEnv.attack_preview`);
2. islanding hysteresis (``eq:island``) turns ``alpha_iso`` into ``I_iso``; tie requests settle
   pairwise, ``P_ij = (p_ij - p_ji) / 2``; during a burst the schedule the attacked MG
   receives over the tie channel is falsified (not when islanded: no schedule crosses an open
   breaker);
3. the compiled DC OPF is re-solved on what the operator *believes* — its loads (state
   estimate or forecast, :mod:`fedrl.env.operator`) and the tie schedule it received — with
   the MTD set-points, the BES set-points and state of charge;
4. the physics runs on the *true* loads: islanded, the paper's proportional shedding and the
   local generators' share of the mismatch; the AC power flow checks the dispatch (a
   non-convergence is a flagged, penalised fallback);
5. measurements ``z = h(x) + e`` (bus injections, from-end flows; meters accurate to 1 % of
   their nominal reading) are taken from the AC state, and the attack is added: the stealthy
   load-level attack (:class:`detection.LoadLevelAttack`) or a sparse one, each with the tie
   falsification masked in the boundary meters;
6. DC WLS state estimation (the DC model's approximation error at the operating point
   removed, see :meth:`MicrogridClusterEnv._estimate`) and the detector (the paper's four
   statistics, 2 votes of 4, with the chi-squared residual test as a solo alarm); the flag
   decides where the next step's loads come from (estimate, or forecast when flagged);
7. the bill (imbalance settlement connected, local costs islanded) and the reward
   ``eq:reward``.

An undetected attack therefore mis-schedules the next import (and the present tie flow) and
costs money at the imbalance price; a detected one costs the forecast's error; islanding cuts
the tie channel and the settlement. Rewards (:class:`RewardWeights`) are normalised by each
MG's own scale. The no-MTD reference cost of ``Delta C`` depends on the MG and the step only
(Algorithm 1 restores baseline loads every episode) and is computed once, at the first reset.

**Tie modes** (``EnvConfig.ties``). ``"coupled"`` (the default) settles, every step, the
requests both ends of a tie make at that step: each MG's step depends on its neighbours'
actions, and every MG draws its measurement noise and attacks from the cluster's shared
streams. ``"scheduled"`` settles each MG's own request against the request its neighbour
*published* for that step beforehand (:meth:`MicrogridClusterEnv.set_tie_schedule`, the paper's
quasi-static exchange schedule; zero until one is set), treats the neighbours as connected
(they follow their schedule), and gives every MG its own noise and attack streams: a
microgrid's trajectory then depends on its own actions, the schedule and the seed only, so an
environment that steps one MG alone (``EnvConfig.agents``, what a federated client runs) and
one that steps all of them give that MG the same steps bit for bit.

The detector is calibrated by Algorithm 1's warm-up (200 steps on the 30-bus cluster, 280 on the
118-bus one; random-uniform actions 60 % of the time, every D-FACTS device at full amplitude 20 %,
no action 20 %; no attacks), then frozen; its
state is saved with :meth:`MicrogridClusterEnv.calibration_state` and restored through
``make_env(calibration=...)``.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from detection import (
    BurstProcess,
    BurstState,
    ConfigHistory,
    DCStateEstimator,
    KalmanTracker,
    Knowledge,
    LoadLevelAttack,
    Meter,
    MultiStatDetector,
    SparseAttack,
    chi2_threshold,
    detection_probability,
)
from fedrl.env.config import EnvConfig, RewardWeights
from fedrl.env.features import CLIP, ObservationBuilder, ObsInputs
from fedrl.env.operator import Operator, Reference
from gridopt import DCOPF, ACMeasurementModel, MeasurementSet, idx
from gridopt.cluster import (
    IslandingController,
    IslandingEventTracker,
    Snapshot,
    net_exports,
    settle_ties,
)
from gridopt.errors import GridoptError
from gridopt.microgrid import ClusterPreset, preset
from gridopt.mtd import InjectionResponse, reading_sigma
from gridopt.opf.accheck import ac_check
from gridopt.sparse_util import matvec

STAGES = ("opf", "ac_check", "estimation", "detector", "other")
# the clock of env.timings (benchmarks set time.process_time to split CPU time by stage)
_clock = time.perf_counter
_IDLE = BurstState(False, None, -1, 0)


def make_env(preset: str = "ieee30", seed: int = 0, **overrides) -> MicrogridClusterEnv:
    """The cluster environment of ``preset`` (``ieee30`` or ``ieee118``)."""
    known = {f.name for f in fields(EnvConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"unknown environment options {sorted(unknown)}; known: "
                        f"{', '.join(sorted(known))}")
    return MicrogridClusterEnv(EnvConfig(preset=preset, seed=seed, **overrides))


class _MG:
    """Per-microgrid machinery: compiled OPF, operator rules, meter, estimator, detector, the
    attacker's state."""

    def __init__(self, mg, cfg: EnvConfig, cluster: ClusterPreset, index: int) -> None:
        self.mg, self.index = mg, index
        self.net = mg.network
        self.opf = DCOPF(self.net, dfacts=mg.dfacts, bes=mg.bes, boundary_bus=mg.boundary_bus,
                         upstream_gens=mg.upstream_gens, dt_h=cluster.dt_h,
                         solver=cfg.opf_solver, v_band=cluster.v_band)
        self.operator = Operator(self.opf, mg.forecast,
                                 imbalance_price_ratio=cfg.imbalance_price_ratio)
        chans = MeasurementSet.dc_default(self.net)
        sigma = cfg.sigma if cfg.sigma is not None else reading_sigma(
            self.net, chans, cfg.meter_accuracy, cfg.meter_floor)
        self.meter = Meter(self.net, chans, model="dc", sigma=sigma)
        self.physics = ACMeasurementModel(self.net, chans)     # z from the AC state
        self.estimator = DCStateEstimator(self.meter)
        self.response = InjectionResponse(self.meter.model)    # the attacker's DC model
        self.inj_rows = np.arange(chans.p_inj.size)             # p_inj of every bus first
        self.detector = MultiStatDetector(self.meter.m, cfg.detector)
        self.kalman = KalmanTracker(self.meter, q=1e-5) if "kalman" in cfg.detector.tests \
            else None
        self.neighbours = cluster.neighbours(index)
        self.islanding = IslandingController(cfg.tau_iso, cfg.t_iso_min)
        self.burst = BurstProcess(cfg.p_atk, cfg.l_min, cfg.l_max, cfg.attack_kinds)
        self.sparse = SparseAttack(cfg.sparse_rho, tuple(cfg.sparse_magnitude))
        tau = cluster.attack_tau if cfg.attack_tau is None else cfg.attack_tau
        tie = cluster.attack_tie if cfg.tie_attack is None else cfg.tie_attack
        self.stealthy = LoadLevelAttack(tau, cfg.attack_ramp, cfg.attack_sign, tuple(tie))
        self.knowledge = Knowledge.parse(cfg.knowledge)
        self.history_len = max(64, self.knowledge.lag + 2)
        n_d, n_b, n_n = len(mg.dfacts), len(mg.bes), len(self.neighbours)
        self.slices = (slice(0, n_d), slice(n_d, n_d + n_b), slice(n_d + n_b, n_d + n_b + n_n),
                       n_d + n_b + n_n)
        cap = cluster.tie_capacity_mw
        self.tie_capacity = cap
        # float64 bounds for clipping (the float32 ones of the Box may round outward)
        self.low = np.r_[[d.dx_min for d in mg.dfacts], [-u.p_mw for u in mg.bes],
                         np.full(n_n, -cap), 0.0]
        self.high = np.r_[[d.dx_max for d in mg.dfacts], [u.p_mw for u in mg.bes],
                          np.full(n_n, cap), 1.0]
        self.e_mwh = np.array([u.e_mwh for u in mg.bes])
        self.dx_max = np.array([max(abs(d.dx_min), abs(d.dx_max)) for d in mg.dfacts])
        ref = self.meter.model.ref
        isl = self.opf.island_slack
        self.island_bus = int(self.net.gen_bus[isl]) if isl is not None else None
        self.va_ref = float(np.deg2rad(self.net.case.bus[ref, idx.VA]))
        levels = np.array([mg.forecast(k)[0].sum() for k in range(mg.k_steps)])
        self.mean_load = float(levels.mean())
        self.level_range = (float(levels.min()) / self.mean_load,
                            float(levels.max()) / self.mean_load)
        self.reset_state()

    def full_mtd(self, rng: np.random.Generator) -> np.ndarray:
        """Every D-FACTS device at its largest amplitude with a random sign: the maximal
        moving-target defence (the ``max_mtd`` policy, the warm-up's MTD steps)."""
        return np.where(rng.random(self.dx_max.size) < 0.5, -self.dx_max, self.dx_max)

    def reset_state(self) -> None:
        """A new episode: batteries at half charge (Algorithm 1), connected, no burst, no
        detector memory, the attacker's view of the D-FACTS history at the base, and the
        operator's first belief the forecast."""
        self.soc = np.array([0.5 * u.e_mwh for u in self.mg.bes])
        self.soc0 = self.soc.copy()
        self.islanding.reset()
        self.burst.reset()
        self.detector.reset()
        self.history = ConfigHistory(self.net.x0, maxlen=self.history_len)
        self.estimator.reset_cache()
        self.v_warm: np.ndarray | None = None       # the AC check's warm start
        self.eta = 0.0
        self.kalman_ready = False
        self.belief = self.mg.forecast(0)[0].copy()
        self.belief_source = "forecast"
        self.next_burst: BurstState = _IDLE
        self.attack_sign, self.attack_tie = 1.0, 0.0
        self.last_imbalance = 0.0


class MicrogridClusterEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` over a cluster of microgrids (see the module docstring)."""

    metadata = {"name": "brfed_microgrid_cluster_v1", "render_modes": []}

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = cfg = config or EnvConfig()
        self.cluster = preset(cfg.preset, cfg.seed, load_noise=cfg.load_noise,
                              load_ar=cfg.load_ar, load_mix=cfg.load_mix,
                              local_capacity=cfg.local_capacity, k_steps=cfg.k_steps,
                              meter_accuracy=cfg.meter_accuracy, meter_floor=cfg.meter_floor)
        names = [mg.name for mg in self.cluster.microgrids]
        if cfg.agents is not None:
            unknown = sorted(set(cfg.agents) - set(names))
            if unknown:
                raise ValueError(f"agents {unknown} are not microgrids of {cfg.preset} "
                                 f"({', '.join(names)})")
        active = [i for i, a in enumerate(names) if cfg.agents is None or a in cfg.agents]
        self.mgs = [_MG(self.cluster.microgrids[i], cfg, self.cluster, i) for i in active]
        self.possible_agents = [m.mg.name for m in self.mgs]
        self._scheduled = cfg.ties == "scheduled"
        # the neighbours' published requests, in units of the tie capacity: [i, j, k] is what
        # MG i asks to export to MG j at step k of an episode (set_tie_schedule)
        self._schedule = np.zeros((len(names), len(names), cfg.k_steps))
        self.agents: list[str] = []
        self.render_mode = None
        self._features = []
        for m in self.mgs:
            gen = m.net.case.gen[m.net.gen_rows]
            self._features.append(ObservationBuilder(
                m.net.n_bus, gen[:, idx.PMAX], m.net.case.bus[:, idx.PD],
                np.array([u.p_mw for u in m.mg.bes]),
                self.cluster.tie_capacity_mw * max(1, len(m.neighbours)), cfg.t_iso_min,
                cfg.k_steps, load_scale_mw=m.mean_load))
        size = self._features[0].size
        if any(f.size != size for f in self._features):
            raise RuntimeError("the microgrids' observations differ in length")
        self._obs_space = {a: spaces.Box(-CLIP, CLIP, shape=(size,), dtype=np.float32)
                           for a in self.possible_agents}
        self._act_space = {m.mg.name: spaces.Box(m.low.astype(np.float32),
                                                 m.high.astype(np.float32), dtype=np.float32)
                           for m in self.mgs}
        self.timings = dict.fromkeys(STAGES, 0.0)
        self.steps_run = 0
        self.calibrated = False
        self._references_ready = False
        if cfg.calibration is not None:
            state = cfg.calibration
            if isinstance(state, (str, Path)):
                state = json.loads(Path(state).read_text())
            self.load_calibration(state)
        self._seed_streams(cfg.seed)
        self._scales: list[tuple[float, float]] = []
        position = {m.index: p for p, m in enumerate(self.mgs)}    # neighbours stepped here
        self.tracker = IslandingEventTracker([[position[j] for j in m.neighbours
                                               if j in position] for m in self.mgs],
                                             self.cluster.dt_h)
        self._k = 0

    # ------------------------------------------------------------------ copies
    def __deepcopy__(self, memo: dict) -> MicrogridClusterEnv:
        """A copy that steps exactly as the original from here on. Through pickle: cvxpy's
        deepcopy gives variables new ids, which the compiled OPFs' value maps are keyed by;
        pickling keeps them (and drops the solver objects, rebuilt at the first solve)."""
        return pickle.loads(pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL))

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space[agent]

    # ------------------------------------------------------------------ reset / calibration
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed_streams(seed)
        if not self._references_ready:
            self._prepare_references()
        if not self.calibrated:
            self.calibrate()
        for m in self.mgs:
            m.reset_state()
            m.opf.compiled.reset_solver()     # an episode never depends on the ones before
        self._k = 0
        self.agents = list(self.possible_agents)
        self.tracker.new_episode()
        self._draw_bursts()
        obs = {}
        for i, m in enumerate(self.mgs):
            gen = m.net.case.gen[m.net.gen_rows]
            obs[m.mg.name] = self._features[i].build(ObsInputs(
                vm=m.net.case.bus[:, idx.VM], pg_mw=gen[:, idx.PG], pd_mw=m.belief,
                soc_frac=m.soc / m.e_mwh, bes_mw=np.zeros(len(m.mg.bes)), eta=0.0,
                islanded=False, hold=0, export_mw=0.0, gross_tie_mw=0.0, step=0,
                mtd_effort=0.0))
        return obs, {a: {"step": 0} for a in self.agents}

    def _seed_streams(self, seed: int) -> None:
        """The random streams of an episode: the cluster's shared noise and attack streams
        (coupled ties), or every MG's own (scheduled ties: independent of the other MGs)."""
        self._rng = np.random.default_rng(seed)
        self._attack_rng = np.random.default_rng([seed, 1])
        for m in self.mgs:
            m.noise_rng = np.random.default_rng([seed, 2, m.index]) if self._scheduled \
                else self._rng
            m.attack_rng = np.random.default_rng([seed, 3, m.index]) if self._scheduled \
                else self._attack_rng

    def set_tie_schedule(self, schedule: np.ndarray) -> None:
        """Publish the tie requests the neighbours make in ``ties="scheduled"`` mode.

        ``schedule[i, j, k]`` is what microgrid ``i`` (0-based, of the whole cluster) asks to
        export to ``j`` at step ``k`` of an episode, as a fraction of the tie capacity in
        ``[-1, 1]`` (negative: import); entries of MG pairs without a tie are not read. It
        holds for every episode until the next call. MG ``i``'s exchange with ``j`` at step
        ``k`` is then ``(p_ij - schedule[j, i, k] * capacity) / 2`` within the capacity, its
        own request ``p_ij`` from its action.
        """
        if not self._scheduled:
            raise ValueError("a tie schedule needs ties='scheduled' (coupled ties settle the "
                             "requests both microgrids make at the same step)")
        n = len(self.cluster.microgrids)
        want = (n, n, self.config.k_steps)
        arr = np.asarray(schedule, dtype=float)
        if arr.shape != want:
            raise ValueError(f"the tie schedule has shape {arr.shape}, expected {want} "
                             "(microgrid, neighbour, step)")
        if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
            raise ValueError("the tie schedule must hold finite fractions of the tie capacity "
                             "in [-1, 1]")
        self._schedule = arr.copy()

    def _prepare_references(self) -> None:
        """Every (MG, step) no-MTD perfect-information bill, and the MGs' scales."""
        self._scales = []
        for m in self.mgs:
            refs = []
            for k in range(self.config.k_steps):
                pd, qd = m.mg.loads(k)
                try:
                    res = m.opf.solve(pd_mw=pd, qd_mvar=qd, soc_mwh=np.array(
                        [0.5 * u.e_mwh for u in m.mg.bes]), ac_check=False)
                    try:
                        ac = ac_check(m.opf, res)
                    except (GridoptError, ValueError, np.linalg.LinAlgError):
                        ac = None
                    refs.append(m.operator.reference(res, ac))
                except GridoptError:
                    refs.append(Reference(float("nan"), float("nan"), float("nan"),
                                          float("nan")))
            m.operator.set_references(refs)
            costs = [r.cost for r in refs if np.isfinite(r.cost)]
            c_base = float(np.mean(costs)) if costs else 1.0
            d_base = float(np.mean([m.mg.loads(k)[0].sum() for k in range(m.mg.k_steps)]))
            self._scales.append((max(abs(c_base), 1e-6), max(d_base, 1e-6)))
        self._references_ready = True

    def calibrate(self, steps: int | None = None,
                  progress: Callable[[int, int, str], None] | None = None) -> None:
        """Algorithm 1's warm-up: clean steps under random, full-amplitude MTD and zero
        actions, then calibrate each MG's detector on them and freeze its thresholds.

        ``progress(done, total, what)`` is called after every warm-up step and every
        detector fitted (``total`` = warm-up steps + microgrids), e.g. to drive a progress
        bar: calibration is the slow part of a first reset (the autoencoders)."""
        cfg = self.config
        if len(self.mgs) != len(self.cluster.microgrids):
            raise ValueError("an environment of a subset of the microgrids cannot calibrate "
                             "(the warm-up steps the whole cluster): pass the full cluster's "
                             "calibration (make_env(..., calibration=...))")
        if not self._references_ready:
            self._prepare_references()
        n = steps or cfg.warmup_steps or self.cluster.warmup_steps
        total = n + len(self.mgs)
        rng = np.random.default_rng([cfg.seed, 7919])       # its own stream: reproducible
        buffers = [[] for _ in self.mgs]
        jvals = [[] for _ in self.mgs]
        nis = [[] for _ in self.mgs]
        for m in self.mgs:
            m.reset_state()
        for t in range(n):
            k = t % cfg.k_steps
            if k == 0:
                for m in self.mgs:
                    m.reset_state()
            actions = {m.mg.name: self._warmup_action(m, rng) for m in self.mgs}
            results = self._physics(actions, k, rng, attacks=False, coupled=True)
            for i, (m, res) in enumerate(zip(self.mgs, results)):
                est, loads = self._estimate(m, res)
                buffers[i].append(res["z"])
                jvals[i].append(est.J)
                if m.kalman is not None:
                    nis[i].append(self._kalman(m, res, est))
                m.belief = m.operator.next_belief(k + 1, loads)
            if progress is not None:
                progress(t + 1, total, "warm-up")
        for i, m in enumerate(self.mgs):
            m.detector.calibrate(np.array(buffers[i]), J=np.array(jvals[i]),
                                 nis=np.array(nis[i]) if m.kalman is not None else None,
                                 chi2_dof=m.estimator.dof)
            m.reset_state()
            if progress is not None:
                progress(n + i + 1, total, f"detector {m.mg.name}")
        self.calibrated = True

    def _warmup_action(self, m: _MG, rng: np.random.Generator) -> np.ndarray:
        """One MG's warm-up action: uniform over its box, or every D-FACTS device at full
        amplitude with a random sign (the rest at zero), or no action at all, with the
        configured fractions."""
        cfg = self.config
        coin = rng.random()
        if coin < cfg.warmup_random_fraction:
            return rng.uniform(m.low, m.high)
        act = np.zeros(m.low.size)
        if coin < cfg.warmup_random_fraction + cfg.warmup_mtd_fraction:
            act[m.slices[0]] = m.full_mtd(rng)
        return act

    def calibration_state(self) -> dict:
        """The frozen detector state of every MG (JSON-serialisable)."""
        if not self.calibrated:
            raise RuntimeError("the environment is not calibrated yet (call reset())")
        return {"preset": self.config.preset, "seed": self.config.seed,
                "detectors": {m.mg.name: m.detector.state_dict() for m in self.mgs}}

    def save_calibration(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.calibration_state()))

    def load_calibration(self, state: dict) -> None:
        if state.get("preset") not in (None, self.config.preset):
            raise ValueError(f"the calibration is for preset {state['preset']!r}, the "
                             f"environment is {self.config.preset!r}")
        dets = state["detectors"]
        for m in self.mgs:
            if m.mg.name not in dets:
                raise ValueError(f"calibration has no detector for {m.mg.name}")
            m.detector = MultiStatDetector.from_state_dict(dets[m.mg.name], self.config.detector)
            if m.detector.m != m.meter.m:
                raise ValueError(f"calibration of {m.mg.name} is for {m.detector.m} channels, "
                                 f"the meter has {m.meter.m}")
        self.calibrated = True

    # ------------------------------------------------------------------ actions
    def _parse(self, actions: dict) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        cfg = self.config
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {', '.join(missing)}")
        extra = [a for a in actions if a not in self.possible_agents]
        if extra:
            raise ValueError(f"unknown agents {', '.join(map(str, extra))}")
        out, notes = {}, {}
        for m in self.mgs:
            name = m.mg.name
            a = np.asarray(actions[name], dtype=float).ravel()
            if a.size != m.low.size:
                raise ValueError(f"{name}: action has {a.size} entries, its space has "
                                 f"{m.low.size} ({len(m.mg.dfacts)} dx, {len(m.mg.bes)} BES, "
                                 f"{len(m.neighbours)} ties, 1 alpha_iso)")
            bad = ~np.isfinite(a)
            replaced = False
            if bad.any():
                if cfg.nan_actions == "raise":
                    raise ValueError(f"{name}: action entries {np.flatnonzero(bad).tolist()} are "
                                     "NaN or Inf (pass nan_actions='replace' to zero them)")
                a = np.where(bad, 0.0, a)
                replaced = True
            clipped = np.clip(a, m.low, m.high)
            excess = float(np.max(np.abs(clipped - a))) if a.size else 0.0
            out[name] = clipped
            # the float32 Box bounds round outward by ~1e-8: that is not a clip
            notes[name] = {"clipped": bool(excess > 1e-6), "clip_amount": excess,
                           "nan_replaced": replaced}
        return out, notes

    # ------------------------------------------------------------------ attacks
    def _draw_bursts(self) -> None:
        """Decide every MG's attack state for the coming step (its own random stream)."""
        for m in self.mgs:
            b = m.burst.step(m.attack_rng)
            if b.active and b.step_in_burst == 0:
                level = float(m.mg.forecast(self._k)[0].sum()) / m.mean_load
                m.attack_sign = m.stealthy.draw_sign(level, 1.0, m.attack_rng)
                m.attack_tie = m.stealthy.draw_tie(m.tie_capacity, m.attack_rng)
            m.next_burst = b

    def attack_preview(self) -> dict[str, bool]:
        """Whether each MG is attacked in the coming step. Ground truth, for oracle
        baselines only (:mod:`fedrl.env.policies`); a defender never sees it."""
        return {m.mg.name: bool(m.next_burst.active) for m in self.mgs}

    def _attacker_x(self, m: _MG) -> np.ndarray:
        return m.knowledge.reactances(m.history)

    # ------------------------------------------------------------------ physics (stages 1-5)
    def _physics(self, actions: dict[str, np.ndarray], k: int, rng: np.random.Generator,
                 *, attacks: bool, coupled: bool = False) -> list[dict]:
        """Stages 1-5 of every MG; ``coupled`` settles the ties coupled whatever the mode
        (the calibration warm-up, which steps the whole cluster)."""
        if self._scheduled and not coupled:
            return self._physics_scheduled(actions, k, attacks=attacks)
        t_other = _clock()
        parts = []
        islanded = []
        for m in self.mgs:
            a = actions[m.mg.name]
            sd, sb, st, ia = m.slices
            iso = m.islanding.step(float(a[ia]))
            islanded.append(iso)
            parts.append((a[sd], a[sb], a[st]))
        requests = {}
        for m, (_, _, tie) in zip(self.mgs, parts):
            for j, p in zip(m.neighbours, tie):
                requests[(m.index, j)] = float(p)
        settled = settle_ties(requests, self.cluster.ties, self.cluster.tie_capacity_mw,
                              islanded)
        exports = net_exports(settled, len(self.mgs))
        results = []
        self.timings["other"] += _clock() - t_other
        for m, (dx, bes_mw, _), iso, export in zip(self.mgs, parts, islanded, exports):
            burst = m.next_burst if attacks else _IDLE
            results.append(self._mg_physics(m, dx, bes_mw, iso, float(export), k, rng, burst,
                                            gross=sum(abs(settled[(m.index, j)])
                                                      for j in m.neighbours)))
        return results

    def _physics_scheduled(self, actions: dict[str, np.ndarray], k: int, *,
                           attacks: bool) -> list[dict]:
        """Stages 1-5 with scheduled ties: each MG settles its own requests against its
        neighbours' published ones, with its own noise stream (no other MG is read)."""
        cap = self.cluster.tie_capacity_mw
        n = len(self.cluster.microgrids)
        results = []
        for m in self.mgs:
            t_other = _clock()
            a = actions[m.mg.name]
            sd, sb, st, ia = m.slices
            iso = m.islanding.step(float(a[ia]))
            requests, ties = {}, []
            for j, p in zip(m.neighbours, a[st]):
                requests[(m.index, j)] = float(p)
                requests[(j, m.index)] = float(self._schedule[j, m.index, k]) * cap
                ties.append((m.index, j))
            islanded = [False] * n
            islanded[m.index] = iso
            settled = settle_ties(requests, ties, cap, islanded)
            flows = [settled[(m.index, j)] for j in m.neighbours]
            self.timings["other"] += _clock() - t_other
            burst = m.next_burst if attacks else _IDLE
            results.append(self._mg_physics(m, a[sd], a[sb], iso, float(sum(flows)), k,
                                            m.noise_rng, burst,
                                            gross=sum(abs(f) for f in flows)))
        return results

    def _mg_physics(self, m: _MG, dx: np.ndarray, bes_mw: np.ndarray, iso: bool,
                    export: float, k: int, rng: np.random.Generator, burst: BurstState, *,
                    gross: float) -> dict:
        t0 = _clock()
        op = m.operator
        base = m.net.base_mva
        # the schedule the operator received: falsified over the tie channel during a burst
        tie_mw = m.attack_sign * m.attack_tie if (burst.active and not iso) else 0.0
        believed_export = export + tie_mw
        pd_b = m.belief
        qd_b = op.believed_q(pd_b)
        x = m.opf.reactances(dx)
        opf_failed, res = False, None
        for attempt in ({"dx": dx, "bes_mw": bes_mw, "export_mw": believed_export},
                        {"dx": None, "bes_mw": None, "export_mw": believed_export}):
            try:
                res = m.opf.solve(pd_mw=pd_b, qd_mvar=qd_b, soc_mwh=m.soc, islanded=iso,
                                  ac_check=False, **attempt)
                break
            except GridoptError:
                opf_failed = True
        if res is not None:
            x = res.reactance                   # x0 if the retry without MTD had to be used
            if opf_failed:
                dx = np.zeros_like(dx)
        t1 = _clock()
        self.timings["opf"] += t1 - t0
        # the physics: true loads (islanded: proportional shedding, shared mismatch)
        pd_t, qd_t = m.mg.loads(k)
        served, served_q, shed = pd_t, qd_t, np.zeros_like(pd_t)
        checked = res
        if res is not None and iso:
            served, served_q, shed, pg = op.island_supply(res, pd_t, qd_t)
            checked = dataclasses.replace(res, pg=pg)
        ac, fallback = None, True
        if res is not None:
            try:
                ac = ac_check(m.opf, checked, v0=m.v_warm, pd_mw=served, qd_mvar=served_q,
                              export_mw=export)
                fallback = not ac.converged
                m.v_warm = ac.v if not fallback else None
            except (GridoptError, ValueError, np.linalg.LinAlgError):
                ac = None
        t2 = _clock()
        self.timings["ac_check"] += t2 - t1
        if res is not None and ac is not None and not fallback:
            v = ac.v
        else:
            va = np.deg2rad(res.va_deg) if res is not None else np.zeros(m.net.n_bus)
            v = np.exp(1j * va)
        m.physics.set_reactance(x)
        z_true = m.physics.h(v)
        z = z_true + rng.normal(size=m.meter.m) * m.meter.sigma
        m.history.push(x)
        c = np.zeros(m.meter.m)
        gamma = 0.0
        if burst.active:
            if burst.kind == "stealthy":
                level = float(m.mg.forecast(k)[0].sum()) / m.mean_load
                gamma = m.stealthy.within(m.attack_sign * m.stealthy.gamma(burst), level,
                                          *m.level_range)
            dp = LoadLevelAttack.injection_change(served / base, gamma, m.opf.boundary_index,
                                                  tie_mw / base)
            if iso and m.island_bus is not None:
                # islanded, the phantom balance goes to the island's slack generator (a
                # phantom import over an open breaker would give the attack away)
                dp[m.island_bus] -= dp.sum() - dp[m.meter.model.ref]
            if np.any(dp):
                c = m.response.vector(dp, self._attacker_x(m))
            if burst.kind == "sparse":
                c = c + m.sparse.vector(z_true, m.meter.sigma, m.attack_rng)
        m.estimator.set_reactance(x)
        self.timings["estimation"] += _clock() - t2
        if res is not None:
            m.soc = np.clip(res.bes.soc_next_mwh, 0.0, m.e_mwh) if len(m.mg.bes) else m.soc
        return {"res": res, "ac": ac, "fallback": fallback, "opf_failed": opf_failed,
                "z": z + c, "z_true": z_true, "c": c, "burst": burst, "islanded": iso,
                "export": export, "believed_export": believed_export, "tie_mw": tie_mw,
                "gamma": gamma, "gross": gross, "x": x, "dx": dx, "pd_true": pd_t,
                "served": served, "shed": shed, "believed": pd_b, "v": v,
                "pg_checked": checked.pg if checked is not None else None}

    # ------------------------------------------------------------------ estimation (stage 6)
    def _estimate(self, m: _MG, r: dict):
        """WLS on the measurements and the loads it recovers.

        The estimator is the DC model ``z = H(x) theta + z0``, with the DC approximation's
        error at the current operating point, ``h(v) - H theta_v - z0``, subtracted from the
        measurements (the ideal hot-start DC model of Stott et al. 2009, "DC power flow
        revisited", at the true point). The residual then holds noise and attacks only, the
        chi-squared law of clean data and the exposure theory of the audit are exact, and an
        attack's effect on the estimate is ``H K c`` — as the MTD literature assumes and as an
        AC estimator with a perfect network model would give to first order.
        """
        t0 = _clock()
        est_ = m.estimator
        th = np.angle(r["v"])
        th = th - th[m.meter.model.ref] + m.va_ref
        offset = r["z_true"] - (matvec(est_.Hs, th[m.meter.model.nonref]) + est_.z0)
        est = est_.estimate(r["z"] - offset)
        r["residual_rise"] = est_.residual_rise(r["c"]) if np.any(r["c"]) else 0.0
        p_hat = (matvec(est_.Hs, est.state) + est_.z0 + offset)[m.inj_rows] * m.net.base_mva
        bes = r["res"].bes.p_mw if r["res"] is not None and len(m.mg.bes) else None
        loads = m.operator.estimated_loads(p_hat, r["pg_checked"], bes, r["islanded"])
        r["offset"] = offset
        self.timings["estimation"] += _clock() - t0
        return est, loads

    def _kalman(self, m: _MG, r: dict, est) -> float:
        if not m.kalman_ready:
            m.kalman.reset(est.state)
            m.kalman_ready = True
        return m.kalman.step(r["z"] - r["offset"], H=m.estimator.H, z0=m.estimator.z0).nis

    # ------------------------------------------------------------------ step
    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        acts, notes = self._parse(actions)
        k = self._k
        results = self._physics(acts, k, self._rng, attacks=True)
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        snaps = []
        last = k + 1 >= self.config.k_steps
        for i, (m, r) in enumerate(zip(self.mgs, results)):
            est, loads = self._estimate(m, r)
            nis = self._kalman(m, r, est) if m.kalman is not None else None
            t1 = _clock()
            verdict = m.detector.step(r["z"], J=est.J, nis=nis)
            m.eta = verdict.score
            t2 = _clock()
            self.timings["detector"] += t2 - t1
            bill = self._bill(m, r, k)
            m.last_imbalance = bill.imbalance_mw
            reward, info = self._reward(m, r, verdict, k, self._scales[i], bill, last)
            info.update(notes[m.mg.name])
            info["J"] = float(est.J)
            info["belief_source"] = m.belief_source
            # the loads of the next step: the estimate, unless it was flagged
            if not last:
                m.belief = m.operator.next_belief(k + 1, None if verdict.flag else loads)
                m.belief_source = "forecast" if verdict.flag else "estimate"
            name = m.mg.name
            rewards[name] = reward
            infos[name] = info
            obs[name] = self._observe(i, m, r, k + 1)
            snaps.append(self._snapshot(r, info, k))
            self.timings["other"] += _clock() - t2
        self.tracker.record(snaps)
        self._k += 1
        self.steps_run += 1
        done = self._k >= self.config.k_steps
        for name in self.agents:
            terms[name] = False
            truncs[name] = done
        if done:
            self.tracker.close(self._k)
            self.agents = []
        else:
            self._draw_bursts()
        return obs, rewards, terms, truncs, infos

    def _bill(self, m: _MG, r: dict, k: int):
        res = r["res"]
        ref = m.operator.references[k]
        if res is None:
            return None
        served = float(np.sum(r["served"]))
        planned = float(np.sum(r["believed"])) - float(res.shed_total_mw)
        guess = served - planned + (r["export"] - r["believed_export"])
        losses = ref.losses_mw if np.isfinite(ref.losses_mw) else 0.0
        return m.operator.settle(res, r["ac"], islanded=r["islanded"],
                                 pg_mw=r["pg_checked"], imbalance_guess_mw=guess,
                                 losses_guess_mw=losses, shed_mw=float(np.sum(r["shed"])))

    def _reward(self, m: _MG, r: dict, verdict, k: int, scale: tuple[float, float], bill,
                last: bool):
        w: RewardWeights = self.config.reward
        c_base, d_base = scale
        ac = r["ac"]
        attack_on = bool(r["burst"].active)
        failed = r["opf_failed"] or r["fallback"]
        ref = m.operator.references[k].cost
        cost = bill.cost if bill is not None else 2.0 * c_base
        delta = cost - ref if np.isfinite(ref) else 0.0
        shed = float(np.sum(r["shed"]))
        n_v = n_ol = 0
        sev, losses = 0.0, 0.0
        vm_min = vm_max = 1.0
        if ac is not None and not r["fallback"]:     # an unconverged iterate says nothing
            n_v = sum(v.kind.startswith("voltage") for v in ac.violations)
            over = [v.value for v in ac.violations if v.kind == "overload"]
            n_ol, sev = len(over), float(np.sum(np.asarray(over) - 100.0) / 100.0) if over else 0.0
            losses = float(ac.losses_mw)
            vm_min, vm_max = float(ac.vm_min), float(ac.vm_max)
        psi = float(np.mean(np.abs(r["dx"]) / m.dx_max)) if m.dx_max.size else 0.0
        stored = 0.0
        if last and m.e_mwh.size:
            # the energy left (or missing) against the episode's start, at the mean import
            # price, in the cost term's units ($ over a step's length)
            value = m.operator.energy_price * float(np.sum(m.soc - m.soc0))
            stored = w.w_storage * w.w_cost * value / (c_base * self.cluster.dt_h)
        terms = {
            "base": w.r_base,
            "cost": -w.w_cost * delta / c_base,
            "voltage": -w.w_volt * n_v,
            "overload": -w.w_ol * n_ol,
            "overload_severity": -w.w_ol_sev * sev,
            "losses": -w.w_loss * losses / d_base,
            "mtd": -w.w_mtd * psi,
            "shed": -w.w_shed * shed / d_base,
            "islanding": -w.w_iso * float(r["islanded"]),
            "detection": w.b_det * float(verdict.flag and attack_on),
            "false_alarm": -w.p_fa * float(verdict.flag and not attack_on),
            "failure": -w.w_fail * float(failed),
            "storage": stored,
        }
        reward = float(sum(terms.values()))
        burst = r["burst"]
        info = {
            "step": k, "attack": {"active": attack_on,
                                  "kind": burst.kind if burst.active else None,
                                  "burst_id": burst.burst_id if burst.active else -1,
                                  "gamma": float(r["gamma"]), "tie_mw": float(r["tie_mw"]),
                                  "residual_rise": float(r["residual_rise"])},
            "detector": {"flag": bool(verdict.flag), "votes": verdict.votes,
                         "score": float(verdict.score), "stats": verdict.stats},
            "cost": cost, "reference_cost": ref, "delta_cost": delta, "shed_mw": shed,
            "imbalance_mw": bill.imbalance_mw if bill is not None else 0.0,
            "imbalance_cost": bill.imbalance_cost if bill is not None else 0.0,
            "load_mw": float(np.sum(r["pd_true"])),
            "believed_load_mw": float(np.sum(r["believed"])),
            "believed_export_mw": float(r["believed_export"]),
            "violations": {"voltage": n_v, "overload": n_ol, "overload_severity": sev},
            "vm_min": vm_min, "vm_max": vm_max, "losses_mw": losses,
            "islanded": bool(r["islanded"]), "hold": m.islanding.hold,
            "export_mw": r["export"], "soc_mwh": m.soc.tolist(),
            "ac_fallback": bool(r["fallback"]), "opf_failed": bool(r["opf_failed"]),
            "mtd_effort": psi, "reward_terms": terms,
        }
        return reward, info

    def _observe(self, i: int, m: _MG, r: dict, step: int) -> np.ndarray:
        res, ac = r["res"], r["ac"]
        pg = res.pg[m.net.gen_rows] if res is not None else np.zeros(m.net.n_gen)
        vm = ac.vm if (ac is not None and not r["fallback"]) else np.ones(m.net.n_bus)
        bes = res.bes.p_mw if (res is not None and len(m.mg.bes)) else np.zeros(len(m.mg.bes))
        effort = float(np.mean(np.abs(r["dx"]) / m.dx_max)) if m.dx_max.size else 0.0
        return self._features[i].build(ObsInputs(
            vm=vm, pg_mw=pg, pd_mw=m.belief, soc_frac=m.soc / m.e_mwh,
            bes_mw=bes, eta=m.eta, islanded=r["islanded"], hold=m.islanding.hold,
            export_mw=r["export"], gross_tie_mw=r["gross"], step=step, mtd_effort=effort,
            imbalance_mw=m.last_imbalance))

    def _snapshot(self, r: dict, info: dict, k: int) -> Snapshot:
        ac = r["ac"]
        vm = ac.vm if (ac is not None and not r["fallback"]) else np.ones(1)
        gen = r["pg_checked"]
        return Snapshot(step=k, islanded=bool(r["islanded"]), attack=info["attack"]["active"],
                        cost=info["cost"], shed_mw=info["shed_mw"], vm_min=float(vm.min()),
                        vm_mean=float(vm.mean()), vm_max=float(vm.max()),
                        generation_mw=float(gen.sum()) if gen is not None else 0.0,
                        load_mw=float(np.sum(r["served"])), export_mw=r["export"],
                        losses_mw=info["losses_mw"])

    # ------------------------------------------------------------------ reporting
    def certified_pd(self, agent: str, residual_rise) -> np.ndarray:
        """The chi-squared test's exact probability of flagging attacked steps of ``agent``
        whose residual rise (``info["attack"]["residual_rise"]``) is ``residual_rise``: the
        WLS residual is ``chi2(m - n, lambda)`` with ``lambda`` the rise under the D-FACTS
        set-points of the step, against the detector's threshold (the residual audit's
        number, step by step; ``alpha`` where the attack lies in ``Col(H)``). Computed on
        demand from the log, not in the step, which never needs it."""
        m = self.mgs[self.possible_agents.index(agent)]
        thr = m.detector.thresholds.get("chi2") if m.detector.thresholds else None
        if thr is None:        # a detector without the residual test: its law's 99th point
            thr = chi2_threshold(m.estimator.dof, 1.0 - m.detector.config.percentile / 100.0)
        return detection_probability(np.asarray(residual_rise, float), m.estimator.dof, thr)

    def islanding_statistics(self) -> dict:
        """``tab:island_real`` over every episode since the environment was built (or since
        :meth:`reset_islanding_statistics`), events still open counted up to now."""
        return self.tracker.statistics()

    def reset_islanding_statistics(self) -> None:
        self.tracker.clear()

    def describe(self) -> dict:
        """Devices and spaces of every MG (for logs and the README)."""
        return {m.mg.name: {"dfacts_rows": [d.row for d in m.mg.dfacts],
                            "bes_buses": [u.bus for u in m.mg.bes],
                            "neighbours": [self.cluster.microgrids[j].name
                                           for j in m.neighbours],
                            "action_size": int(m.low.size)} for m in self.mgs}

    def close(self) -> None:
        pass
