"""`app.py bench`: per-step time of the SCP controller by mode, QP backend, horizon and data size,
with IPOPT (through CasADi) as a peer on the same nonconvex problems.

The problems are `Controller.plan` calls recorded in seeded closed-loop runs at kappa = 0 (the
paper's formulation, which the IPOPT peer models), with the run's models cut down or extended to N
rows (`problems`). Every solver starts from the captured previous plan, shifted; IPOPT from exactly
the starts the SCP runs from, with their penalised rows, and both are scored by the controller's
merit phi (`ipopt`). The solvers solve each problem back to back, the order rotating from problem to
problem (`solves`); the rows, growth exponents and speed targets are `rows` and `report`.
"""

from .driver import bench

__all__ = ["bench"]
