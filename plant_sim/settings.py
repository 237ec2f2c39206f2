"""How a plant paces and guards a run: :class:`PlantSettings` and the defaults ``pide plant`` and ``pide up`` use."""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.enums import RunMode

__all__ = ["DEFAULT_HOLD_S", "DEFAULT_LINGER_S", "DEFAULT_MISS_BUDGET_PCT", "DEFAULT_RATE_HZ", "DEFAULT_REPUBLISH_S",
           "DEFAULT_TIMEOUT_S", "DEFAULT_WAIT_TIMEOUT_S", "PlantSettings"]

#: defaults of the run settings (``pide plant`` and ``pide up`` take them from here)
DEFAULT_RATE_HZ = 200.0
DEFAULT_TIMEOUT_S = 5.0
DEFAULT_HOLD_S = 0.25
DEFAULT_REPUBLISH_S = 1.0
DEFAULT_WAIT_TIMEOUT_S = 30.0
DEFAULT_LINGER_S = 0.2
#: realtime deadline budget: a run that misses more than this share of its deadlines ends ``late`` [%]
DEFAULT_MISS_BUDGET_PCT = 1.0


@dataclass
class PlantSettings:
    """How the plant paces and guards a run (defaults above).

    Attributes
    ----------
    mode : RunMode
        ``LOCKSTEP`` or ``REALTIME``.
    rate_hz : float
        Realtime: control periods per wall second [Hz].
    timeout_s : float
        Lockstep: longest wait for the control answering a state [s]; also how long a vanished
        controller may stay away.
    hold_s : float
        Realtime: longest hold of the newest valid U after it arrived [s], then U = 0.
    republish_s : float
        Lockstep: publish the awaited state again after this long without its control [s]
        (0: never).
    miss_budget_pct : float
        Realtime: the share of deadlines a run may miss and still end ``ok`` [%]; past it the run ends
        ``late`` (0: not one miss; 100: never late).
    """

    mode: RunMode = RunMode.LOCKSTEP
    rate_hz: float = DEFAULT_RATE_HZ
    timeout_s: float = DEFAULT_TIMEOUT_S
    hold_s: float = DEFAULT_HOLD_S
    republish_s: float = DEFAULT_REPUBLISH_S
    miss_budget_pct: float = DEFAULT_MISS_BUDGET_PCT

    def validate(self) -> "PlantSettings":
        """Raise ``ValueError`` naming the option that is wrong; return self."""
        try:
            self.mode = RunMode(self.mode)
        except ValueError:
            raise ValueError(f"plant mode must be lockstep or realtime, got {self.mode!r}") from None
        if self.mode not in (RunMode.LOCKSTEP, RunMode.REALTIME):
            raise ValueError(f"--mode must be lockstep or realtime, got {self.mode.value!r}")
        if self.mode is RunMode.REALTIME and not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"--rate must be a positive number of Hz, got {self.rate_hz}")
        if not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise ValueError(f"--timeout must be > 0 s, got {self.timeout_s}")
        if not (self.hold_s >= 0 and math.isfinite(self.hold_s)):
            raise ValueError(f"--hold must be >= 0 s, got {self.hold_s}")
        if not (self.republish_s >= 0 and math.isfinite(self.republish_s)):
            raise ValueError(f"--republish must be >= 0 s, got {self.republish_s}")
        if not 0 <= self.miss_budget_pct <= 100:   # also refuses NaN
            raise ValueError(f"--miss-budget must be a share of the deadlines between 0 and 100 %, "
                             f"got {self.miss_budget_pct}")
        return self
