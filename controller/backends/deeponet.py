"""The ``deeponet`` backend: the paper's DeepONet ``(tau, x, u) -> U``.

The network runs through its exactly equivalent folded form
(:meth:`controller.nets.DeepONet.folded`: the input-independent trunk merged into the first
head layer). Runtimes (``runtime=``):

- ``"onnx"``: ONNX Runtime (one thread) on the export beside the checkpoint
  (``deeponet.onnx``, made by ``python -m controller.onnx_export CHECKPOINT``; used only if its
  recorded checkpoint hash matches). About 3x faster than TorchScript at batch 1 here.
- ``"torchscript"``: the folded model traced and frozen with TorchScript.
- ``"eager"``: the plain PyTorch model.
- ``"auto"`` (default): ``"onnx"`` when onnxruntime and a matching export are there, else
  ``"torchscript"``.

Delay samples pass through :func:`controller.delay_rules.sanitize_tau` first (positive floor, class
projection).
"""

from __future__ import annotations

import numpy as np
import torch

from controller.backends.base import BackendBase, check_state
from controller.learned import build_from_checkpoint, check_compatible, load_checkpoint
from controller.delay_rules import TAU_FLOOR, sanitize_tau


class DeepONetBackend(BackendBase):
    """Learned control operator; see the module docstring.

    Parameters
    ----------
    checkpoint : str or Path, optional
        A ``deeponet`` checkpoint; default the shipped ``controller/checkpoints/deeponet.pt``.
    n : int, optional
        Grid intervals of the scenario; a checkpoint for another grid is refused.
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    runtime : str
        ``"auto"`` (default), ``"onnx"``, ``"torchscript"`` or ``"eager"`` (module docstring).
    optimized : bool
        Kept for compatibility: ``False`` means ``runtime="eager"``.
    """

    name = "deeponet"

    def __init__(self, checkpoint=None, n: int | None = None, c=None, f=None, optimized: bool = True,
                 runtime: str = "auto", **_):
        self.checkpoint = load_checkpoint(checkpoint, "deeponet")
        check_compatible(self.checkpoint, n=n, c=c, f=f)
        self.model = build_from_checkpoint(self.checkpoint)
        self.n = self.model.n
        n1 = self.n + 1
        self._buf = np.zeros((1, 3, n1, n1), dtype=np.float32)
        self._inp = torch.from_numpy(self._buf)       # shares memory with _buf
        if not optimized:
            runtime = "eager"
        if runtime not in ("auto", "onnx", "torchscript", "eager"):
            raise ValueError(f"deeponet: runtime must be auto, onnx, torchscript or eager, got {runtime!r}")
        self._ort = None
        if runtime in ("auto", "onnx"):
            why = self._open_onnx(self.checkpoint["_path"])
            if why is not None and runtime == "onnx":
                raise ValueError(f"deeponet: runtime 'onnx' unavailable: {why}")
            runtime = "onnx" if why is None else "torchscript"
        self.runtime = runtime
        if runtime == "torchscript":
            import warnings

            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)   # torch.jit is deprecated in 2.13
                self._fn = torch.jit.freeze(torch.jit.trace(self.model.folded().eval(), self._inp))
        elif runtime == "eager":
            self._fn = self.model
        self._floor = TAU_FLOOR
        self._tau_key: bytes | None = None

    def _open_onnx(self, checkpoint_path) -> str | None:
        """Open the ONNX export of the checkpoint with ONNX Runtime; return why not, or None."""
        from controller.onnx_export import METADATA_KEY, file_sha256, onnx_path_for

        try:
            import onnxruntime as ort
        except ImportError:
            return "onnxruntime is not installed"
        path = onnx_path_for(checkpoint_path)
        if not path.is_file():
            return f"no export {path} (python -m controller.onnx_export {checkpoint_path})"
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        recorded = sess.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if recorded != file_sha256(checkpoint_path):
            return f"{path} was exported from another checkpoint (hash mismatch); export it again"
        self._ort = sess
        self._ort_feed = {"inp": self._buf}
        return None

    def control(self, tau, x, u) -> float:
        """Boundary control ``U`` for one state.

        Parameters
        ----------
        tau, x : ndarray, shape (n+1,)
            Delay (seconds) and state on the grid.
        u : ndarray, shape (n+1, n+1)
            Delay state ``u[i, j] = u(s_i, r_j)``.

        Returns
        -------
        float
        """
        tau, x, u = check_state(self.n, tau, x, u)
        key = tau.tobytes()
        if key != self._tau_key:
            self._buf[0, 1] = sanitize_tau(tau, self._floor)[:, None]
            self._tau_key = key
        self._buf[0, 0] = u
        self._buf[0, 2] = x[:, None]
        if self._ort is not None:
            return float(self._ort.run(None, self._ort_feed)[0][0])
        with torch.inference_mode():
            return float(self._fn(self._inp)[0])


def make(checkpoint=None, **options) -> DeepONetBackend:
    """Registry factory: ``make_backend("deeponet", checkpoint=..., n=..., c=..., f=...)``."""
    return DeepONetBackend(checkpoint=checkpoint, **options)
