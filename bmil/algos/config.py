"""Typed configs, one per concern. Every hyperparameter of the paper's appendix and of the
original implementation has one field here, with that value as its default.

Paper appendix: conv encoders (2 layers, kernel 3, stride 1, padding 1, 5 filters),
lambda_1 = lambda_2 = lambda_3 = 0.2, rollout c = 5, 50 demonstrations, replay of 1,000
trajectories, RMSProp 3e-4 with linear decay, GAE gamma 0.99 / lambda 0.95. Section 4:
GRU of 256, MLPs of 64x64, k in {1, 5}. The rest is from the original implementation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass
class ModelConfig:
    belief: bool = True  # a GRU belief module b_t over (o_t, a_{t-1})
    belief_dim: int = 256
    obs_encoder: list = field(default_factory=lambda: [64, 64])
    act_encoder: int = 64
    hidden: list = field(default_factory=lambda: [64, 64])  # actor, critic and discriminator MLPs
    # The original implementation feeds [b_t, o_t] to actor, critic and D; the paper's text
    # writes pi(a|b) and D(b, a). Set *_reads_obs False for the paper's text.
    policy_reads_belief: bool = True
    policy_reads_obs: bool = True
    disc_reads_belief: bool = True
    disc_reads_obs: bool = True
    disc_recurrent: bool = False  # D has its own GRU (GAIL-RR)
    obs_stack: int = 1  # feed-forward input of o_t and the (obs_stack - 1) previous observations
    log_std_init: float = 0.0  # the original used -1 for Ant
    # The networks (belief input a_{t-1}, D's a_t, the replay's actions) read the agent's action
    # clipped to the action space, i.e. what the environment executed; log pi uses the raw Gaussian
    # sample. Squashed (SAC/TQC) experts never leave the box, so raw samples outside it would tell
    # D "agent" for free. False: raw samples everywhere, as the 2018 code (unsquashed experts).
    clip_actions: bool = True
    mean_init_gain: float = 0.01
    # Belief regularizers
    reg_terms: list = field(default_factory=lambda: ["forward", "inverse", "action"])
    ks: list = field(default_factory=lambda: [1, 5])
    # "original": multi-step windows one step longer than k (a_{t-1..t+k-1} -> o_{t+k}), as the
    # authors' code; "paper": the text's g(b_t, a_{t:t+k-1}) -> o_{t+k}. k = 1 is the same in both.
    window: str = "original"
    reg_space: str = "obs"  # "obs" (normalized raw observations) or "encoding" (appendix)
    reg_hidden: list = field(default_factory=lambda: [64, 64])
    conv_filters: list = field(default_factory=lambda: [5, 5])
    conv_kernel: int = 3

    def horizons(self) -> list[int]:
        """Prediction horizon n of each k: n = k for k = 1 or the paper's windows, k + 1 otherwise."""
        if self.window not in ("original", "paper"):
            raise ValueError(f"window must be 'original' or 'paper', got {self.window!r}")
        return [k if (k == 1 or self.window == "paper") else k + 1 for k in self.ks]


@dataclass
class LossConfig:
    gamma: float = 0.99
    gae_lambda: float = 0.95
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    reward_eps: float = 1e-3  # r = -log(1 - D + eps)
    disc_coef: float = 0.2
    agent_label: tuple = (0.0, 0.2)  # soft labels, redrawn every iteration
    expert_label: tuple = (0.8, 1.0)
    imitation_coef: float = 0.2  # L^IM enters the belief loss with weight -imitation_coef
    reg_coef: float = 0.2  # lambda_1 = lambda_2 = lambda_3
    # "task_aware": belief trained by actor, critic and L^IM (BMIL); "agnostic": belief detached
    # from actor, critic and D and trained only by L^AR (the forward 1-step prediction).
    belief_training: str = "task_aware"
    # "gail" (adversarial imitation, the paper) or "bc" (behavioural cloning on the expert streams:
    # no environment steps but evaluation; run.timesteps then counts expert transitions used)
    objective: str = "gail"
    onpolicy_reg: bool = True  # 1-step terms on the on-policy and expert streams
    # Time-limit ends: False treats them as terminal (no bootstrap), as the 2018 code did;
    # True bootstraps V(b, o) at the final observation.
    bootstrap_truncation: bool = False
    # "joint": one clip_grad_norm_ at max_grad_norm over model *and* discriminator gradients after
    # both backward passes, then both optimizers step (the 2018 code; D's step is scaled by the
    # model's gradient norm). "model": the model's gradient clipped alone, D unclipped.
    grad_clip: str = "joint"
    # Which D the belief's L^IM reads: "pre_update", the same D as the reward and D's own loss,
    # both optimizers stepping together (the 2018 code); "post_update", D after its step.
    imitation_disc: str = "pre_update"
    # On-policy 1-step regularizers: "all_rows", one mean over the 24 + 8 agent and expert rows
    # (the 2018 code); "per_stream", a mean over agent rows plus a mean over expert rows (~2x weight).
    onpolicy_reg_mean: str = "all_rows"
    # Masked regularizer entries (windows past an episode's end): "all" zeroes them but counts them
    # in the mean (the 2018 code); "valid" averages over valid entries only.
    reg_mask_mean: str = "all"
    # The inverse 1-step target at an episode start: "first_obs" predicts o_0 itself, with a_{-1} = 0
    # (the 2018 code); "mask" leaves the entry out.
    inverse_first: str = "first_obs"


@dataclass
class OptimConfig:
    lr: float = 3e-4
    disc_lr: float = 3e-4
    alpha: float = 0.99
    eps: float = 1e-5
    linear_decay: bool = True


@dataclass
class RolloutConfig:
    num_envs: int = 24  # agent streams
    num_expert_streams: int = 8
    rollout_len: int = 5  # c
    num_demos: int = 50
    replay_episodes: int = 1000
    replay_streams: int = 32  # replay starts once this many complete episodes exist
    offpolicy_updates: int = 1  # per on-policy update
    # Truncated BPTT over K = tbptt_updates updates. "sawtooth": the belief is detached only when the
    # update counter is a multiple of K, so gradients run back 1 to K windows (the 2018 code, K = 10:
    # 5 to 50 steps); "sliding": always the last K windows. Either way the GRU is re-run with the
    # current weights over the stored inputs from a detached start state; K = 1 detaches every update.
    tbptt: str = "sawtooth"
    tbptt_updates: int = 10
    # Expert stream i draws its demonstrations only from its own share demos[i::num_expert_streams]
    # (the 2018 code); False: every stream draws from all of them.
    expert_partition: bool = True
    obs_clip: float = 10.0
    # "gymnasium" (SyncVectorEnv) or "envpool" (EnvPool's C++ pool, faster; for the tasks whose
    # EnvPool dynamics match Gymnasium's, see bmil.envs.vector.ENVPOOL_TASKS). Evaluation always
    # runs on Gymnasium.
    env_backend: str = "gymnasium"


@dataclass
class RunConfig:
    timesteps: int = 7_500_000  # agent environment steps (the paper's 10M counted expert streams too)
    eval_every: int = 250_000
    eval_episodes: int = 10  # periodic evaluations (seeds 10000 + i)
    # The final score: this many episodes on seeds final_eval_seed + i, which training never uses
    # (training environments reset with seeds below 10^9).
    final_eval_episodes: int = 50
    final_eval_seed: int = 1_000_000_000
    checkpoint_minutes: float = 5.0
    log_every: int = 10  # updates between CSV/TensorBoard rows
    device: str = "cpu"
    threads: int = 1  # torch threads (small nets: intra-op threads only add overhead here); 0 = torch default
    progress: bool = True


@dataclass
class TrainConfig:
    algo: str = "bmil"
    task: str = "Hopper-P"
    seed: int = 0
    demos_path: str | None = None
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = migrate(d)
        subs = {"model": ModelConfig, "loss": LossConfig, "optim": OptimConfig, "rollout": RolloutConfig, "run": RunConfig}
        for k, c in subs.items():
            if k in d:
                v = dict(d[k])
                for f in dataclasses.fields(c):
                    if f.name in v and isinstance(v[f.name], list) and isinstance(f.default, tuple):
                        v[f.name] = tuple(v[f.name])
                d[k] = c(**v)
        return cls(**d)


# What a field meant before it existed: a config saved without it ran with this behaviour.
LEGACY = {
    ("model", "clip_actions"): False,  # raw Gaussian samples everywhere
    ("loss", "bootstrap_truncation"): True,
    ("loss", "grad_clip"): "model",
    ("loss", "imitation_disc"): "post_update",
    ("loss", "onpolicy_reg_mean"): "per_stream",
    ("loss", "reg_mask_mean"): "valid",
    ("loss", "inverse_first"): "mask",
    ("rollout", "tbptt"): "sliding",
    ("rollout", "tbptt_updates"): 1,
    ("rollout", "expert_partition"): False,
}


def migrate(d: dict) -> dict:
    """Upgrade a saved config dict (config.json, a checkpoint or model.pt) to the current fields.

    The one place that knows old files: a field missing from a saved config gets the value that
    reproduces how that run trained (``LEGACY``), not today's default."""
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    for (sec, name), value in LEGACY.items():
        if sec in d:
            d[sec].setdefault(name, value)
    return d


def paper_timesteps(agent_steps: int, cfg: TrainConfig) -> int:
    """The paper's "timesteps" counted the expert streams too: agent steps * (24 + 8) / 24."""
    r = cfg.rollout
    return int(agent_steps * (r.num_envs + r.num_expert_streams) / r.num_envs)


def agent_steps_for(paper_steps: int, cfg: TrainConfig) -> int:
    r = cfg.rollout
    return int(paper_steps * r.num_envs / (r.num_envs + r.num_expert_streams))
