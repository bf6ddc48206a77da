"""One pyramid level of inverse-compositional Gauss-Newton, batched, with per-sample stopping.

- :mod:`~kornia_lk.solver.options`: :class:`SolverOptions` (the defaults, in one place) and :class:`Status`.
- :mod:`~kornia_lk.solver.gradients`: template gradients.
- :mod:`~kornia_lk.solver.cost`: the template side (:class:`TemplateState`) and the residual pass.
- :mod:`~kornia_lk.solver.sampling`: bilinear sampling and channel reductions (the CPU tiling switch).
- :mod:`~kornia_lk.solver.normal_equations`: ``H`` and ``b`` from per-pixel weights.
- :mod:`~kornia_lk.solver.step`: the damped solve and step sizes.
- :mod:`~kornia_lk.solver.loop`: the iterations (:class:`LevelSolver`).

Only :class:`SolverOptions` and :class:`Status` are for users and tools; the rest serves :mod:`kornia_lk.lk`.
"""

from __future__ import annotations

from kornia_lk.solver.options import SolverOptions, Status

__all__ = ["SolverOptions", "Status"]
