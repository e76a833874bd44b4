"""World constants shared by the reward, the plots and the metrics; units in every name."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MarginZones:
    """The paper's two margin zones around every obstacle surface (section II-B, Fig. 3).

    Inside the soft margin (d_hard < d_obs <= d_soft) the margin reward pushes back moderately; inside
    the hard margin (d_obs <= d_hard) it grows like 1/d_obs. The paper gives no values; these leave
    a ~1 kg quadrotor (0.23 m arms) room to pass between prisms 2.5 m apart.
    """

    d_soft_m: float = 1.5
    """Outer edge of the soft margin zone, metres from the nearest obstacle surface."""
    d_hard_m: float = 0.6
    """Outer edge of the hard margin zone, metres from the nearest obstacle surface."""

    def __post_init__(self) -> None:
        if not 0.0 < self.d_hard_m < self.d_soft_m:
            raise ValueError(f"need 0 < d_hard_m < d_soft_m, got d_hard_m={self.d_hard_m}, "
                             f"d_soft_m={self.d_soft_m}")


DEFAULT_MARGINS = MarginZones()
