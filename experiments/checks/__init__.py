"""Checks of the renderer and the reference against stored numbers, invariants and closed forms
(``ivrom regress``, ``ivrom stress``).

Modules, one per concept:

- :mod:`~experiments.checks.regress`: the stored metric baselines and the checks against them;
- :mod:`~experiments.checks.stress`: adversarial scenes, each against a named invariant;
- :mod:`~experiments.checks.slab_law`: the slab's multiple-only reflectance in closed form;
- :mod:`~experiments.checks.white_slab`: the reference's path termination near albedo 1;
- :mod:`~experiments.checks.transport_models`: the transport-grounded indirect models measured
  on the slab and the phantom;
- :mod:`~experiments.checks.cli`: the commands' registration and their runs.

No module is imported with the package, so that ``ivrom --help`` loads none of their libraries.
"""

__all__ = ["cli", "regress", "slab_law", "stress", "transport_models", "white_slab"]
