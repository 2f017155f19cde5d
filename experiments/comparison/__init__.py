"""``ivrom compare`` and ``ivrom metrics``: IVROM's rows scored against the Mitsuba reference.

Modules, one per concept:

- :mod:`~experiments.comparison.compare`: the rows and the comparator (:func:`compare`);
- :mod:`~experiments.comparison.metrics`: the image metrics and their noise floors;
- :mod:`~experiments.comparison.metric_registry`: what each metric is, one record per key;
- :mod:`~experiments.comparison.metrics_schema`: the JSON Schema of ``metrics.json``;
- :mod:`~experiments.comparison.verdict`: the comparison's answer, computed from its numbers;
- :mod:`~experiments.comparison.report`: the report's panels, EXRs, HTML and Markdown;
- :mod:`~experiments.comparison.cli`: the two commands' registration and their runs.

No module is imported with the package (``from experiments.comparison import metrics``), so that
``ivrom --help`` loads none of their libraries.
"""

__all__ = ["cli", "compare", "metric_registry", "metrics", "metrics_schema", "report", "verdict"]
