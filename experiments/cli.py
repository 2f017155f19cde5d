"""The comparator's command line: which group registers each command of ``ivrom``.

Each group's ``cli`` module registers its commands and runs them (``compare`` and ``metrics``
in :mod:`experiments.comparison.cli`, ``bench`` in :mod:`experiments.performance.cli`, …); this
table imports only the group of the command asked for, so that registering or running one
command imports none of the other groups' modules.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["COMMANDS", "add_experiment_command", "add_experiment_commands"]


def add_experiment_command(sub, name: str) -> None:
    """Register the comparator's command ``name`` on the ``ivrom`` parser's subparsers, with
    those that share its registration (``sweep`` and ``plot``); only its group is imported."""
    _GROUP[name]()[name](sub)


def add_experiment_commands(sub) -> None:
    """Register every command of :data:`COMMANDS`, each once, in that order."""
    done: set = set()
    for name in COMMANDS:
        register = _GROUP[name]()[name]
        if register not in done:
            done.add(register)
            register(sub)


def _comparison() -> dict[str, Callable]:
    from experiments.comparison.cli import REGISTER

    return REGISTER


def _convergence() -> dict[str, Callable]:
    from experiments.convergence.cli import REGISTER

    return REGISTER


def _studies() -> dict[str, Callable]:
    from experiments.studies.cli import REGISTER

    return REGISTER


def _checks() -> dict[str, Callable]:
    from experiments.checks.cli import REGISTER

    return REGISTER


def _performance() -> dict[str, Callable]:
    from experiments.performance.cli import REGISTER

    return REGISTER


#: Each command of the comparator and its group's table of registrations (imported when asked).
_GROUP: dict[str, Callable[[], dict[str, Callable]]] = {
    "compare": _comparison,
    "converge": _convergence,
    "sweep": _studies,
    "plot": _studies,
    "metrics": _comparison,
    "bench": _performance,
    "regress": _checks,
    "calibrate": _studies,
    "stress": _checks,
    "heldout": _studies,
    "study": _studies,
}
#: The comparator's commands, in the order ``ivrom --help`` lists them.
COMMANDS = tuple(_GROUP)
