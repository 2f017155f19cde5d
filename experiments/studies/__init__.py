"""Studies over many scenes: sweeps on Dask, the tracking study, the study suite, held-out fits
and calibration (``ivrom sweep``, ``plot``, ``study``, ``heldout``, ``calibrate``).

Modules, one per concept:

- :mod:`~experiments.studies.sweep`: the sweep machinery: its file format, the Dask worker and
  driver, the output folder;
- :mod:`~experiments.studies.tracking`: how well IVROM's parts follow Mitsuba's estimators
  across a sweep (``ivrom plot``);
- :mod:`~experiments.studies.study`: every indirect model scored on the study suite's families;
- :mod:`~experiments.studies.heldout`: each indirect model fitted on half of a sweep's
  conditions and scored on the other half;
- :mod:`~experiments.studies.calibrate`: IVROM's free parameters fitted to Mitsuba's multiple
  scattering;
- :mod:`~experiments.studies.cli`: the commands' registration and their runs.

No module is imported with the package, so that ``ivrom --help`` loads none of their libraries.
"""

__all__ = ["calibrate", "cli", "heldout", "study", "sweep", "tracking"]
