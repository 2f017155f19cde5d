"""Experiments comparing IVROM with the Mitsuba reference, one subpackage per concern:

- :mod:`experiments.comparison`: ``ivrom compare`` and ``metrics``: the rows, the metrics, the
  verdict and the report;
- :mod:`experiments.convergence`: ``ivrom converge``: the model's error apart from the grid's;
- :mod:`experiments.studies`: sweeps, the tracking study, the study suite, held-out fits and
  calibration;
- :mod:`experiments.checks`: the regression baselines, the stress cases and the slab laws;
- :mod:`experiments.performance`: ``ivrom bench``, its peers and engine candidates;
- :mod:`experiments.figures`: the figures' shared style, for every group;
- :mod:`experiments.cli`: which module registers each command.

No module is imported with the package: each command imports what it uses
(``from experiments.comparison import metrics``), so that ``ivrom --help`` loads none of their
libraries.
"""
