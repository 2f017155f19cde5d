"""``ivrom converge``: IVROM's error split into its optical model's part and its discretization's.

Modules, one per concept:

- :mod:`~experiments.convergence.converge`: the refinement levels, Richardson extrapolation of
  the metrics and the command's table, plots and ``converge.json``;
- :mod:`~experiments.convergence.continuum`: the continuum image and the split of a row's error
  in image space;
- :mod:`~experiments.convergence.cli`: the command's registration and its run.

No module is imported with the package, so that ``ivrom --help`` loads none of their libraries.
"""

__all__ = ["cli", "continuum", "converge"]
