"""``ivrom bench``: what IVROM's speed buys, measured on this machine.

Modules, one per concept:

- :mod:`~experiments.performance.bench`: the bench's sections, ``bench.json`` and its plots;
- :mod:`~experiments.performance.peers`: other volume renderers timed beside IVROM (VTK);
- :mod:`~experiments.performance.engine_candidates`: engines measured against the fused one;
- :mod:`~experiments.performance.cli`: the command's registration and its run.

No module is imported with the package, so that ``ivrom --help`` loads none of their libraries.
"""

__all__ = ["bench", "cli", "engine_candidates", "peers"]
