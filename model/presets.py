"""Model sizes and the Beta policy's parameterisations by name: what configurations and the CLI
name without building a network (no torch here)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum


# How the policy head's 2·d outputs (x1, x2) give Beta(α, β) per action dimension (o = beta_offset):
#   alpha-beta (the paper):     α = softplus(x1) + o, β = softplus(x2) + o
#   mean-concentration (ecd):   m = sigmoid(x1), κ = exp(x2), α = m·κ + o, β = (1 − m)·κ + o
#   il-mean (ecd):              m = the IL head's action on [0, 1] (clipped to the bounds), κ = exp(x2),
#                               α = m·κ + o, β = (1 − m)·κ + o (x1 unused)
# The second and third move the mean at the same rate whatever the spread: with α-β outputs a
# sharp Beta (α + β in the thousands, as a steering precision of 0.005 1/m over [-0.3, 0.3] needs)
# shifts its mean only as fast as the outputs' sums move. The third starts PPO from the IL policy
# itself: closed-loop driving is that sensitive to the curvature's mean (docs/ppo.md).
class BetaParam(StrEnum):
    ALPHA_BETA = "alpha-beta"
    MEAN_CONCENTRATION = "mean-concentration"
    IL_MEAN = "il-mean"


BETA_PARAMS = tuple(p.value for p in BetaParam)


class LayoutName(StrEnum):
    """Token layouts by name (`--layout`, model/tokens.py LAYOUTS)."""

    PAPER = "paper"  # the SPEC's: the route as the store's RDP rectangles
    PATH = "path"  # the route slots hold the logged path sampled at fixed arc lengths (issue 39)
    PATH_CLOCK = "path-clock"  # `path` and the time left with the pace it needs in the ego token (issue 40)

    @classmethod
    def of_record(cls, layout: dict) -> LayoutName:
        """The name of a TokenLayout's record (its to_dict: `route` absent or rdp is the paper's)."""
        if layout.get("route", "rdp") == "rdp":
            return cls.PAPER
        return cls.PATH_CLOCK if layout.get("clock") else cls.PATH


LAYOUT_HELP = ("Token layout: paper (the route as RDP rectangles), path (the logged path sampled at fixed arc "
               "lengths) or path-clock (path, and the time left with the pace it needs in the ego token; "
               "docs/model.md).")  # fmt: skip


class Preset(StrEnum):
    """Model sizes by name (`--preset`)."""

    PAPER = "paper"  # BERT-mini (SPEC §4)
    TINY = "tiny"  # for CPUs and tests
    FAST = "fast"  # a late-fusion MLP encoder (no attention) for PPO at scale on CPUs


@dataclass(frozen=True)
class EncoderConfig:
    layers: int
    hidden: int
    heads: int
    ffn: int
    dropout: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LateFusionConfig:
    """The late-fusion encoder (GPUDrive/PufferDrive's): every token through a small MLP whose first
    layer is its type's own, max-pooled per token type, the pooled vectors fused by an MLP into
    the latent. No attention: its cost grows linearly with the tokens."""

    hidden: int  # the latent's size (the heads' input), as in EncoderConfig
    token_hidden: int  # the per-token MLP's width
    dropout: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[Preset, EncoderConfig | LateFusionConfig] = {
    Preset.PAPER: EncoderConfig(layers=4, hidden=256, heads=4, ffn=1024),
    Preset.TINY: EncoderConfig(layers=2, hidden=64, heads=2, ffn=128, dropout=0.0),
    Preset.FAST: LateFusionConfig(hidden=64, token_hidden=64),
}
