"""What a training run is built from: :class:`TrainConfig`, the paper's values as defaults.

Paper (Algorithm 1, Experimental Setup): R = 100 rounds, K = 48 steps, minibatch 64, 10 PPO
epochs, actor lr 3e-4, critic lr 1e-3, gamma 0.99, GAE lambda 0.95, clip 0.2, entropy 0.01,
value 0.5, max grad norm 0.5, trim ratio beta = 0.25, sigma_DP = 0.01. Ours where it is silent
(each measured or standard, see the README): ``episodes`` (E_ep) = 6 per round, an encoder of
one hidden layer of 128 and a 128 embedding, heads of 64, initial log-std -0.5 (-1 for the
MTD amplitude, one per MG, which starts at the devices' full range: full amplitude is the
measured optimum and a policy started at half of it climbs there too slowly, see the README),
Adam eps 1e-5, orthogonal init, per-minibatch advantage normalisation, value clipping, a
running observation normaliser private to each MG.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from fedrl.agent.ppo import PPOConfig

MODES = ("fl", "local", "central")
CRITICS = ("private", "central")
MTD_ACTIONS = ("amplitude", "setpoint")
MTD_DISTS = ("gaussian", "beta")
RULES = ("fedavg", "median", "trimmed_mean", "krum", "reward_weighted")
BYZ_ATTACKS = ("scaled", "gaussian", "sign_flip", "alie", "ipm", "score_lying", "label_flip")
PRESETS = ("ieee30", "ieee118")
# bumped when the code changes what a run of the same configuration gives, so that stored runs
# (``brfed study --root``) are trained again instead of reused: 2 = the residual test at its
# exact chi-squared law and the full-amplitude MTD warm-up steps
RUN_VERSION = 2


class ConfigError(ValueError):
    """A training configuration that cannot run (the message names the field)."""


@dataclass
class TrainConfig:
    preset: str = "ieee30"
    mode: str = "fl"
    rounds: int = 100
    episodes: int = 6
    aggregator: str = "reward_weighted"
    beta: float = 0.25                 # trim ratio of trimmed_mean and reward_weighted
    krum_f: int = 1
    byzantine: int = 0                 # how many clients attack (the last ones)
    byz_attack: str = "scaled"
    byz_start: int = 0                 # the first round they attack in
    dp_sigma: float = 0.0              # 0: no DP noise
    dp_clip: float = 0.5
    dp_delta: float = 1e-5
    seed: int = 0
    envs: int = 1
    critic: str = "private"
    hidden: tuple[int, ...] = (128,)
    embed: int = 128
    head_hidden: int = 64
    log_std_init: float = -0.5        # every action's initial log-std (normalised units) ...
    log_std_dfacts: float = -1.0      # ... but the MTD amplitude's, which starts narrower
    mtd_action: str = "amplitude"     # D-FACTS: amplitude, directions drawn (or "setpoint")
    mtd_shared: bool = True           # one amplitude for all of an MG's D-FACTS devices
    mtd_init: float = 1.0             # the MTD amplitude the policy starts at (0: none)
    # the amplitude's distribution: "gaussian" (clipped to the box, as every other action) or
    # "beta" (fedrl.agent.networks.BoxPolicy: no mass outside [0, 1], so that the policy can
    # act at full amplitude only by concentrating there; the deployed action is its mode)
    mtd_dist: str = "gaussian"
    torch_threads: int = 1
    reward_window: int = 1             # R_i: the client's mean step reward over this many rounds
    env: dict = field(default_factory=dict)    # make_env overrides
    # how the microgrids' tie requests meet: "coupled" (every step, the requests both ends make
    # at that step) or "scheduled" (each MG against the schedule its neighbours published at
    # the start of the round, server.tie_schedule: what the Flower engine runs, each client
    # stepping its own MG); the schedule's levels, in units of the tie capacity, and blocks
    ties: str = "coupled"
    tie_scale: float = 0.5
    tie_block: int = 12
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        if isinstance(self.ppo, dict):
            self.ppo = PPOConfig(**self.ppo)
        self.hidden = tuple(int(h) for h in self.hidden)
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(msg)
        need(self.preset in PRESETS, f"preset must be one of {', '.join(PRESETS)}, got "
                                     f"{self.preset!r}")
        need(self.mode in MODES, f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        need(self.mtd_action in MTD_ACTIONS, f"mtd_action must be amplitude or setpoint, got "
                                             f"{self.mtd_action!r}")
        need(0.0 <= self.mtd_init <= 1.0, f"mtd_init must be in [0, 1], got {self.mtd_init}")
        need(self.mtd_dist in MTD_DISTS, f"mtd_dist must be gaussian or beta, got "
                                         f"{self.mtd_dist!r}")
        need(self.mtd_dist == "gaussian" or self.mtd_action == "amplitude",
             "mtd_dist beta needs mtd_action amplitude (a Beta is over [0, 1])")
        need(self.critic in CRITICS, f"critic must be private or central, got {self.critic!r}")
        need(self.aggregator in RULES, f"aggregator must be one of {', '.join(RULES)}, got "
                                       f"{self.aggregator!r}")
        need(self.byz_attack in BYZ_ATTACKS, f"byz-attack must be one of "
                                             f"{', '.join(BYZ_ATTACKS)}, got {self.byz_attack!r}")
        need(isinstance(self.rounds, int) and self.rounds >= 1,
             f"rounds must be an integer >= 1, got {self.rounds!r}")
        need(isinstance(self.episodes, int) and self.episodes >= 1,
             f"episodes must be an integer >= 1, got {self.episodes!r}")
        need(isinstance(self.envs, int) and self.envs >= 1, f"envs must be an integer >= 1, "
                                                            f"got {self.envs!r}")
        need(self.episodes % self.envs == 0,
             f"episodes ({self.episodes}) must be a multiple of envs ({self.envs}): every "
             "copy runs the same number of episodes")
        need(0 <= self.byzantine < 4, f"byzantine must be in [0, 3] (4 clients), got "
                                      f"{self.byzantine}")
        need(self.byzantine == 0 or self.mode == "fl",
             "Byzantine clients attack the federation: they need mode fl")
        need(self.byz_start >= 0, "byz-start must be >= 0")
        need(0 <= self.beta < 0.5, f"beta must be in [0, 0.5), got {self.beta}")
        need(self.dp_sigma >= 0 and self.dp_sigma == self.dp_sigma and
             self.dp_sigma != float("inf"), f"dp-sigma must be finite and >= 0, got "
                                            f"{self.dp_sigma}")
        need(self.dp_clip > 0 and self.dp_clip != float("inf"),
             f"dp-clip must be positive and finite, got {self.dp_clip}")
        need(0 < self.dp_delta < 1, f"dp-delta must be in (0, 1), got {self.dp_delta}")
        need(self.reward_window >= 1, "reward_window must be >= 1")
        need(self.torch_threads >= 1, "torch_threads must be >= 1")
        need(self.embed >= 1 and all(h >= 1 for h in self.hidden) and self.head_hidden >= 1,
             "network sizes must be >= 1")
        from fedrl.env import EnvConfig
        from fedrl.env.config import TIE_MODES
        need(self.ties in TIE_MODES, f"ties must be coupled or scheduled, got {self.ties!r}")
        need(0.0 <= self.tie_scale <= 1.0, f"tie_scale must be in [0, 1], got {self.tie_scale}")
        need(isinstance(self.tie_block, int) and self.tie_block >= 1,
             f"tie_block must be >= 1, got {self.tie_block}")
        known = {f.name for f in fields(EnvConfig)} - {"preset", "seed", "calibration"}
        unknown = set(self.env) - known
        need(not unknown, f"unknown environment options {sorted(unknown)}")
        need(not {"ties", "agents"} & set(self.env), "the tie mode is the training option "
                                                     "ties, not an environment override")

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown training options {sorted(unknown)}")
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        """From a run folder's ``config.json`` or a TOML/JSON file of these fields."""
        return cls.from_dict(cls.read_fields(path))

    @staticmethod
    def read_fields(path: str | Path) -> dict:
        """The fields a run folder's ``config.json`` or a TOML/JSON file sets, as written
        (what it leaves out takes the default in :meth:`from_dict`)."""
        p = Path(path)
        text = p.read_text()
        if p.suffix == ".toml":
            import tomllib
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
        table = data.get("train", data) if isinstance(data, dict) else data
        if not isinstance(table, dict):
            raise ConfigError(f"a table of training options is needed, got "
                              f"{type(table).__name__}")
        return table

    def key(self) -> str:
        """A hash of everything that changes the result (not ``envs`` or ``torch_threads``,
        which change only the speed): studies reuse finished runs by it. It covers the
        environment's resolved settings, defaults included, and :data:`RUN_VERSION`: a run
        made before a default or the code's result changed is not reused as a current one."""
        from fedrl.env import EnvConfig

        d = self.to_dict()
        for k in ("envs", "torch_threads"):
            d.pop(k)
        if d["ties"] == "coupled":              # the schedule's settings are unused then
            for k in ("tie_scale", "tie_block"):
                d.pop(k)
        env = asdict(EnvConfig(preset=self.preset, seed=self.seed, **self.env))
        for k in ("preset", "seed", "calibration"):
            env.pop(k)
        d["env"] = env                          # resolved: a default spelled out is no change
        d["run_version"] = RUN_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()
                              ).hexdigest()[:16]

    def client_names(self) -> list[str]:
        return [f"mg_{i + 1}" for i in range(4)]

    def k_steps(self) -> int:
        """Steps per episode (the environment's ``k_steps``, overridable in ``env``)."""
        from fedrl.env import EnvConfig
        return int(self.env.get("k_steps", EnvConfig.k_steps))
