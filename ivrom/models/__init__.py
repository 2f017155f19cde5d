"""The optical models, one file each, and the one place they are registered (:data:`REGISTRY`).

A model is a :class:`~ivrom.models.model.Model` record: its name, description and citation,
its own ``[ivrom]`` settings (parsed and range-checked from the record by :mod:`ivrom.scene`),
what it needs of the renderer, whether the fused engine renders it, and its indirect term's
hooks for the NumPy engine. The renderer, the scene format and experiments/ read these records;
none of them tests a model's name. Adding a model is one file here and its module's name, one
line, in :data:`MODULES` (docs/design.md, "Adding a model").
"""

from __future__ import annotations

import importlib

from ivrom.errors import InputError
from ivrom.models.model import FitRange, Model, Setting

__all__ = [
    "INDIRECT_MODELS",
    "MODELS",
    "MODULES",
    "REGISTRY",
    "FitRange",
    "Model",
    "Setting",
    "get_model",
]

#: The registry: each model's module in this package (its record is the module's ``MODEL``),
#: in ``--model``'s order.
MODULES: tuple[str, ...] = (
    "absorption",
    "blinn_phong",
    "direct",
    "indirect",
    "ivrom",
    "kniss",
    "oz",
    "kniss_diffusion",
    "diffusion",
)
#: Every model by name, in ``--model``'s order.
REGISTRY: dict[str, Model] = {
    m.name: m for m in (importlib.import_module(f"{__name__}.{x}").MODEL for x in MODULES)
}
#: The models' names.
MODELS: tuple[str, ...] = tuple(REGISTRY)
#: The models that replace IVROM's indirect term (compared, like ``indirect``, with
#: multiple − single scattering).
INDIRECT_MODELS: tuple[str, ...] = tuple(n for n, m in REGISTRY.items() if m.indirect_model)


def get_model(name: str | Model) -> Model:
    """The registered model ``name`` (a :class:`Model` itself is returned as it is: a record
    can be rendered before it is registered, as experiments/checks/transport_models.py measures
    one).

    Raises
    ------
    InputError
        ``unknown model 'x' (choose from absorption, …)``.
    """
    if isinstance(name, Model):
        return name
    model = REGISTRY.get(name) if isinstance(name, str) else None
    if model is None:
        raise InputError(f"unknown model {name!r} (choose from {', '.join(MODELS)})")
    return model
