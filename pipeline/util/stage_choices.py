"""The stages' named choices as enums, in a module without torch or matplotlib: the CLI builds its
options from them (and from sim/choices.py), so `ecd --help` answers at once."""

from __future__ import annotations

from enum import StrEnum


class Mode(StrEnum):
    SCENES = "scenes"
    GRID = "grid"
    EPISODES = "episodes"


class Format(StrEnum):
    GIF = "gif"  # animation
    PNG = "png"  # 4 frames, 2 x 2


class Method(StrEnum):
    RANDOM = "random"  # K uniformly
    SNE = "sne"  # SNE-Sampling: t-SNE + k-means over encoder latents (pipeline/sample.py)


class HeadInit(StrEnum):
    """How PPO's policy and value heads start (the encoder always comes from the IL checkpoint)."""

    FRESH = "fresh"  # freshly initialised (the paper: only the encoder is pre-trained)
    DISTILL = "distill"  # the policy head fitted to the IL head first (ecd's option)


class Critic(StrEnum):
    """Where PPO's value head reads its input (pipeline/training/ppo_policy.py ActorCritic)."""

    SEPARATE = "separate"  # its own copy of the IL encoder (ecd's default before issue 27)
    SHARED = "shared"  # the policy's latent, trained by both losses (SB3's default; the paper's w_value weighs it)
    DETACHED = "detached"  # the policy's latent without gradient
    SMALL = "small"  # its own late-fusion encoder (the fast preset's), freshly initialised: ecd's default


class GradClip(StrEnum):
    """How PPO clips the gradient norm before each optimiser step (pipeline/training/ppo_policy.py)."""

    JOINT = "joint"  # one norm over the policy's and the critic's parameters together (cleanrl, SB3)
    SEPARATE = "separate"  # each at max_grad_norm on its own: a large value gradient does not shrink the policy's


class AnchorKL(StrEnum):
    """Which KL PPO's anchor measures (pipeline/training/ppo_policy.py ActorCritic, issue 40)."""

    FULL = "full"  # KL(π ‖ π_start): the mean's shift and the spread's change
    MEAN = "mean"  # KL(π at the start's spread ‖ π_start): the mean's shift alone, the spread free to move


class RewardScaling(StrEnum):
    """How PPO scales rewards before GAE and the value targets (pipeline/training/reward_scale.py)."""

    NONE = "none"  # as the reward form gives them
    RETURN_STD = "return-std"  # divided by the running standard deviation of the discounted return


class LossUnits(StrEnum):
    NORMALIZED = "normalized"  # weights apply to actions / half their range (Waymax's normalize_actions)
    RAW = "raw"


class DataMode(StrEnum):
    MEMORY = "memory"  # every IL sample in RAM, one exact permutation per epoch
    STREAM = "stream"  # token shards read lazily through a shuffle buffer, each rank its own shards


class LrSchedule(StrEnum):
    CONSTANT = "constant"  # the paper
    COSINE = "cosine"  # to 0 over all epochs' steps


class RecordFormat(StrEnum):
    """What a WOMD TFRecord holds (ingest tells them apart by content; the names of the manifest's "formats")."""

    TF_EXAMPLE = "tf_example"  # tf.train.Example, WOMD's tf_example/ files
    SCENARIO = "scenario"  # Scenario proto, WOMD's scenario/ files


class ReportMode(StrEnum):
    """What `ecd report` tabulates (pipeline/report.py; the paired tables: pipeline/episodes/paired.py)."""

    COMPARE = "compare"  # every run against a baseline, paired per setting (agents + shift)
    ROBUSTNESS = "robustness"  # the primary metric lost to Ego-Shifting per planner, against a baseline's loss
    SNE_VS_RANDOM = "sne-vs-random"  # SNE-sampled against random subsets, paired per (K, agents, seed)
    FAILURES = "failures"  # first failure kinds per intention and family, what every planner fails, frames


class Trainer(StrEnum):
    """Which trainer's runs `ecd report --mode sne-vs-random` pairs (run folders eval-TRAINER-...)."""

    PPO = "ppo"
    IL = "il"


class PcaMode(StrEnum):
    """`ecd bench sample --pca`: which settings each pool's SNE-Sampling runs with (pipeline/bench/sample_bench.py)."""

    DEFAULT = "default"  # as `ecd sample` runs it: pools above SneSettings.pca_above on their principal components
    OFF = "off"  # the neighbour search on the full latents at any pool size
    BOTH = "both"  # each pool both ways, in one run
