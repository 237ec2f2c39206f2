"""The quadrature rule shared by the plant and the controller: 2-point Gauss-Legendre on [0, 1].

On an interval ``[a, a + w]`` the nodes are ``a + w * GL2_NODES`` and each weighs ``w / 2``; the rule is exact
for cubics. The plant's delayed source (:mod:`plant_sim.characteristics`), the kernel's boundary term
(:mod:`controller.backstepping`), the grid gains (:mod:`controller.gains`) and the history weights
(:mod:`controller.history_gains`) all place their nodes with it.
"""

from __future__ import annotations

import numpy as np

#: the 2 nodes of Gauss-Legendre on [0, 1], ``1/2 -+ 1/(2 sqrt 3)``, shape (2,); weights 1/2 each
GL2_NODES = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
