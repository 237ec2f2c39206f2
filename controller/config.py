"""What a controller node is told: its settings, checked once, the same from the command line
(:func:`pide_cli.controller.config_from_args`) and from code."""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.options import check_backend_flags
from services import keys
from services.enums import NodeName

__all__ = ["ControllerConfig", "DEFAULT_META_TIMEOUT_S", "CACHE_SIZE"]

#: seconds a run metadata query may take
DEFAULT_META_TIMEOUT_S = 5.0
#: gains kept per backend: enough for a fleet with a delay per plant
CACHE_SIZE = 1024


@dataclass
class ControllerConfig:
    """The settings of a controller node.

    Attributes
    ----------
    runs : str
        A run id, or a run pattern with ``*`` / ``**`` chunks (``fleet/*``).
    backend : str
        The applied backend.
    shadow : str or None
        A second backend computed on the same state and published on ``shadow/<name>``, never applied.
    checkpoint, shadow_checkpoint : str or None
        Checkpoints of learned backends (default: the shipped ones).
    kernel_n : int or None
        Exact backend: the kernel's grid (default: the run's n).
    guard : str or None
        Runtime-assurance guard around a learned applied backend (``"exact"``).
    tau_noise : float or None
        The applied backend's delay filter: the noise of the delay samples [time units] (``--tau-noise``).
    meta_timeout_s : float
        How long a run metadata query may take [s].
    replica : str or None
        This controller's replica name: runs are shared with the other replicas of ``group``.
    group : str
        Replica group.
    worker : bool or None
        Compute on a worker thread that batches the states of all runs (default: for patterns).
    exit_on_end : bool
        End when the run ends (with a pattern: when every run seen has ended).
    join : bool
        Serve a run that another controller already serves (without replicas a second controller
        is refused, since two controllers would both answer every state).
    cache_size : int
        Gains kept per backend that caches them.
    wait_for : tuple of str
        Nodes of a run (``recorder``, ``plant``) that this controller must see alive before it declares that it
        serves the run (``--wait-for``; :mod:`controller.serve_gate` says why).
    """

    runs: str = "default"
    backend: str = "exact"
    shadow: str | None = None
    checkpoint: str | None = None
    shadow_checkpoint: str | None = None
    kernel_n: int | None = None
    guard: str | None = None
    tau_noise: float | None = None
    meta_timeout_s: float = DEFAULT_META_TIMEOUT_S
    replica: str | None = None
    group: str = "default"
    worker: bool | None = None
    exit_on_end: bool = False
    join: bool = False
    cache_size: int = CACHE_SIZE
    wait_for: tuple[str, ...] = ()

    @property
    def single(self) -> bool:
        """One run (not a pattern)."""
        return not keys.is_pattern(self.runs)

    @property
    def use_worker(self) -> bool:
        """Whether states are computed on the batching worker thread."""
        return (not self.single) if self.worker is None else bool(self.worker)

    def validate(self) -> "ControllerConfig":
        """Raise ``ValueError`` naming the option that is wrong; return self."""
        if keys.is_pattern(self.runs):
            keys.check_run_pattern(self.runs)
        else:
            keys.check_run(self.runs)
        check_backend_flags(self.backend, self.shadow, checkpoint=self.checkpoint, kernel_n=self.kernel_n,
                            guard=self.guard, shadow_checkpoint=self.shadow_checkpoint, tau_noise=self.tau_noise)
        if not (math.isfinite(self.meta_timeout_s) and self.meta_timeout_s > 0):
            raise ValueError(f"--meta-timeout must be > 0 s, got {self.meta_timeout_s}")
        if self.replica is not None:
            keys.check_chunk(self.replica, "replica name")
        keys.check_chunk(self.group, "replica group")
        for node in self.wait_for:
            if node not in (NodeName.PLANT, NodeName.RECORDER):
                raise ValueError(f"--wait-for: {node!r} is not a node a controller can wait for (plant, recorder)")
        if self.cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {self.cache_size}")
        return self
