"""Sweeps: a grid of scene variants, each compared with its Mitsuba reference, run on Dask.

A sweep file names a base scene and axes of dotted scene keys; every point of the grid is one
:func:`experiments.comparison.compare.compare` (all decomposed rows), run as a Dask task and
appended to ``DIR/results.jsonl`` when it finishes (docs/sweeps.md). Modules, one per concept:

- :mod:`~experiments.studies.sweep.spec`: the sweep file, its points and their ids;
- :mod:`~experiments.studies.sweep.worker`: one point, as a Dask worker runs it, and its record;
- :mod:`~experiments.studies.sweep.driver`: the cluster, the order the points run in, resuming;
- :mod:`~experiments.studies.sweep.results`: the output folder (``sweep.json``,
  ``results.jsonl``), read by the analysis without importing the driver.

No module is imported with the package, so that ``ivrom --help`` loads none of their libraries.
"""

__all__ = ["driver", "results", "spec", "worker"]
