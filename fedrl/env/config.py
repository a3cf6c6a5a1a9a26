"""What a cluster environment is built from: :class:`EnvConfig` and the reward weights.

The defaults are the paper's where it gives a value (``tau_iso``, ``T_iso_min``, ``p_atk``,
the burst lengths, the warm-up, the voltage band) and documented choices elsewhere; every
field can be overridden through ``make_env(preset, seed, **overrides)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from detection import DetectorConfig, Knowledge
from detection.detector import MIN_CALIBRATION_STEPS

TIE_MODES = ("coupled", "scheduled")


@dataclass
class RewardWeights:
    """Weights of ``eq:reward``. Costs, losses and shedding enter relative to the MG's own
    scale (``C_base`` its mean no-MTD cost, ``D_base`` its mean load), so that one unit of
    reward means the same in every microgrid; the detection bonus ``b_det = 1`` is the unit.

    Why each weight is what it is:

    * ``w_cost = 10``: a 10 % cost increase costs as much as a detection earns. Undetected
      attacks cost through the imbalance settlement (tens of percent of the cost per step),
      the MTD redispatch and losses a few percent: the cost term is what makes an attack
      matter and what makes MTD's own price visible.
    * ``w_volt = 0.05`` per bus outside the band, ``w_ol = 0.1`` per overloaded branch and
      ``w_ol_sev = 1`` per 100 % of summed excess loading: security violations the AC check
      finds, small per element so that a case's standing violations (case30's branch 10 runs
      above its MVA rating at the peak) do not swamp the signal.
    * ``w_loss = 1`` x losses / load: 3 % losses cost 0.03 (losses are already in the cost
      through the import; this term only keeps the paper's).
    * ``w_mtd = 0.2`` x mean ``|dx| / dx_max``: the D-FACTS devices' wear and the operator's
      reluctance to move its network. Full effort on every step costs 0.2 a step, a fifth of
      the base reward: MTD on clean steps is clearly a loss, so a policy has to learn when to
      move the network.
    * ``w_shed = 20`` x shed / load: shedding 5 % of the load costs 1. Shedding happens only
      islanded at the peak (local generation covers 90 % of the peak load), so this is the
      price of islanding at the wrong hour.
    * ``w_iso = 0.5`` per islanded step: the breaker operation, the lost tie exchange and the
      exposure of running alone, on top of the costlier local generation that the cost term
      already counts. Islanding through a whole burst (4-8 steps) costs 2-4, less than the tie
      falsification it stops costs connected, more than a clean step's worth.
    * ``b_det = 1``, ``p_fa = 0.5``: the paper's detection bonus and false-alarm penalty. A
      false alarm also costs through the forecast fallback (a worse load picture than the
      state estimate).
    * ``w_fail = 2``: an OPF failure or an AC-check fallback (ours; the paper has no term).
    * ``w_storage = 1``: the energy left in the batteries at the end of an episode, priced at
      the MG's mean import price, enters in the cost term's units (x ``w_cost``), so that
      draining the batteries on the last steps earns nothing.
    """

    r_base: float = 1.0
    w_cost: float = 10.0        # x Delta C / C_base
    w_volt: float = 0.05        # x buses outside the voltage band
    w_ol: float = 0.1           # x branches above 100 % loading
    w_ol_sev: float = 1.0       # x sum of (loading - 100 %) / 100 %
    w_loss: float = 1.0         # x losses / D_base
    w_mtd: float = 0.2          # x mean |dx| / dx_max
    w_shed: float = 20.0        # x shed / D_base
    w_iso: float = 0.5          # x islanded
    b_det: float = 1.0          # detection of an active attack
    p_fa: float = 0.5           # false alarm
    w_fail: float = 2.0         # OPF failure or AC-check fallback (our addition)
    w_storage: float = 1.0      # terminal stored-energy value, in units of the cost term


def default_detector() -> DetectorConfig:
    """The paper's four statistics (2 votes of 4) with the chi-squared residual test beside
    them as a solo alarm: Algorithm 1 calibrates a chi-squared threshold, and the residual
    test is where D-FACTS moving-target defence acts (a stealthy attack stays below the four
    raw-measurement statistics by construction)."""
    return DetectorConfig(tests=("magnitude", "mahalanobis", "autoencoder", "cusum", "chi2"),
                          tau_vote=2, solo=("chi2",))


@dataclass
class EnvConfig:
    """Everything an environment is built from; the defaults are the paper's where it says."""

    preset: str = "ieee30"
    seed: int = 0
    k_steps: int = 48
    tau_iso: float = 0.5
    t_iso_min: int = 4
    # attacks (eq:fdi): bursts, their kinds and what the attacker knows
    p_atk: float = 0.45
    l_min: int = 3
    l_max: int = 8
    attack_kinds: dict = field(default_factory=lambda: {"sparse": 0.5, "stealthy": 0.5})
    knowledge: str = "base"
    # the stealthy load-level attack (detection.LoadLevelAttack): the largest believed-load
    # change as a fraction of the load, its ramp, its direction rule, and the tie-schedule
    # falsification as a fraction of one tie's capacity ((0, 0) switches it off); None takes
    # the preset's stealth budget (ieee30: 15 % and 0.5-1 tie; ieee118: 5 % and 0.25-0.5)
    attack_tau: float | None = None
    attack_ramp: int = 3
    attack_sign: str = "toward_mean"
    tie_attack: tuple[float, float] | None = None
    # the sparse attack: a fraction of the channels, each moved by a fraction of its reading
    sparse_rho: float = 0.1
    sparse_magnitude: tuple[float, float] = (0.02, 0.06)
    # meters: accurate to a fraction of their nominal reading, with a floor (p.u.); sigma,
    # when given, overrides both with one standard deviation for every channel (p.u.)
    meter_accuracy: float = 0.01
    meter_floor: float = 0.002
    sigma: float | None = None
    detector: DetectorConfig = field(default_factory=default_detector)
    warmup_steps: int | None = None
    warmup_random_fraction: float = 0.6
    # warm-up steps at full D-FACTS amplitude (random signs, other controls at zero): the
    # raw-measurement tests then know the flows a maximal moving-target defence produces, which
    # uniform draws (10 % amplitude on average) never reach together. The rest of the warm-up
    # (0.2) takes no action. Against the paper's random 0.75 / zero 0.25 it cut the trained
    # defender's false alarms from 0.0225 to 0.0133 (seed 1, 40 episodes; max_mtd's 0.0127 ->
    # 0.0109 over 3 seeds), at the price of the autoencoder voting on 4-8 % instead of 2-4 % of
    # the stealthy steps without MTD (the flag, which needs two votes, is unchanged)
    warmup_mtd_fraction: float = 0.2
    reward: RewardWeights = field(default_factory=RewardWeights)
    nan_actions: str = "raise"          # or "replace": NaN/Inf become 0 and the step is flagged
    # Clarabel: in the environment the set-points jump every step, which defeats OSQP's warm
    # start (measured on ieee30: median 0.9 ms and worst 2 ms against 2 ms and 96 ms)
    opf_solver: str | None = "CLARABEL"
    calibration: str | dict | None = None
    # loads (gridopt.microgrid.preset): forecast error AR(1), per-MG load mix, local supply
    load_noise: float = 0.05
    load_ar: float = 0.9
    load_mix: float = 0.3
    local_capacity: float = 0.9
    # the real-time imbalance price, as a multiple of the MG's mean marginal import price
    imbalance_price_ratio: float = 3.0
    # how the tie requests of neighbouring microgrids meet (MicrogridClusterEnv.set_tie_schedule):
    # "coupled" settles the requests both MGs make at the same step (every MG's step depends on
    # its neighbours' actions); "scheduled" settles each MG's own request against the one its
    # neighbour published beforehand for that step (the paper's quasi-static exchange
    # schedule), so that a microgrid steps independently of the others' actions and streams
    ties: str = "coupled"
    # the microgrids this environment steps (None: all); a subset needs ties="scheduled"
    agents: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.reward, dict):
            self.reward = RewardWeights(**self.reward)
        if isinstance(self.detector, dict):
            self.detector = DetectorConfig(**self.detector)
        if self.nan_actions not in ("raise", "replace"):
            raise ValueError("nan_actions must be 'raise' or 'replace'")
        if self.ties not in TIE_MODES:
            raise ValueError(f"ties must be 'coupled' or 'scheduled', got {self.ties!r}")
        if self.agents is not None:
            if isinstance(self.agents, str) or not all(isinstance(a, str) for a in self.agents):
                raise ValueError(f"agents must be a sequence of microgrid names, got "
                                 f"{self.agents!r}")
            self.agents = tuple(self.agents)
            if not self.agents or len(set(self.agents)) != len(self.agents):
                raise ValueError(f"agents must name distinct microgrids, got {self.agents!r}")
            if self.ties != "scheduled":
                raise ValueError("stepping a subset of the microgrids needs ties='scheduled' "
                                 "(coupled ties need every microgrid's request)")
        Knowledge.parse(self.knowledge)
        if self.imbalance_price_ratio < 0:
            raise ValueError("imbalance_price_ratio must be >= 0")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError("sigma must be positive")
        if self.warmup_steps is not None and not (
                isinstance(self.warmup_steps, int) and self.warmup_steps >= MIN_CALIBRATION_STEPS):
            raise ValueError(f"warmup_steps must be an integer >= {MIN_CALIBRATION_STEPS} (the "
                             f"detectors' shortest calibration buffer), got {self.warmup_steps!r}")
        fr, fm = self.warmup_random_fraction, self.warmup_mtd_fraction
        if not (0.0 <= fr <= 1.0 and 0.0 <= fm <= 1.0 and fr + fm <= 1.0):
            raise ValueError("warmup_random_fraction and warmup_mtd_fraction must be in [0, 1] "
                             f"with a sum <= 1 (the rest are no-MTD steps), got {fr!r} and {fm!r}")
        if self.tie_attack is not None:
            self.tie_attack = tuple(self.tie_attack)
        self.sparse_magnitude = tuple(self.sparse_magnitude)
