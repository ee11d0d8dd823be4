"""Device facts: one :class:`~benchtool.sensors.model.SensorModel` per sensor model, and the registry.

Every module in this package except :mod:`~benchtool.sensors.model` describes one model and names its
description ``SENSOR``; importing the package registers each (so a second model, say an ADIS16448,
is one new file here). The rest of the code reaches a part's facts through the model it is given:
a decoded batch's ``sensor`` (picked by the decoder from the INFO frame's PROD_ID,
:func:`by_product_id`), or :func:`get` by name (a profile's ``device.model``).

Identification policy (:meth:`SensorModel.identity_findings`), the same for every source: what
PROD_ID and SENS_AVG read on connect say, and whether that is a warning or a refusal:

    the model's PROD_ID       fine;
    one of its aliases        (the ADIS16405's 0x4105, the datasheet's misprint) a warning;
    0x0000 / 0xFFFF           nothing answers on the SPI bus: refused;
    anything else             another product: refused;
    SENS_AVG[10:8] invalid    no gyro range code, so the samples' scale is unknown: refused, even forced.

A source whose host reads the registers itself before streaming (FX3, IIO) can stop before it
records nonsense: :func:`identify` raises on a refusal (``force=True`` downgrades the forcible ones
to warnings). A bench bridge only streams (its INFO frame comes with the data, which are being
recorded): it calls :func:`identify` with ``can_refuse=False`` and every finding is a warning in the
capture.
"""

from __future__ import annotations

import importlib
import pkgutil

from .model import DeviceInfo, Finding, SensorModel  # noqa: F401

_BY_NAME: dict = {}
_BY_PRODUCT_ID: dict = {}
DEFAULT_NAME = "ADIS16405"  # the model of a capture whose PROD_ID no model claims (and of old captures)


def register(model: SensorModel) -> SensorModel:
    """Make ``model`` known by its name and its product ids (a later registration of the same name
    replaces the earlier)."""
    for pid in model.product_ids:
        other = _BY_PRODUCT_ID.get(pid)
        if other is not None and other.name != model.name:
            raise ValueError(f"PROD_ID 0x{pid:04X} of {model.name} is already {other.name}'s")
    _drop(model.name)
    _BY_NAME[model.name] = model
    for pid in model.product_ids:
        _BY_PRODUCT_ID[pid] = model
    return model


def unregister(name: str) -> None:
    """Forget the model ``name`` (a test's fake model); the default model stays."""
    if name == DEFAULT_NAME:
        raise ValueError(f"the default model {name} cannot be removed")
    _drop(name)


def _drop(name: str) -> None:
    model = _BY_NAME.pop(name, None)
    for pid in (model.product_ids if model is not None else ()):
        if _BY_PRODUCT_ID.get(pid) is model:
            del _BY_PRODUCT_ID[pid]


def models() -> list:
    return list(_BY_NAME.values())


def default() -> SensorModel:
    return _BY_NAME[DEFAULT_NAME]


def get(name: str | None) -> SensorModel:
    """The model named ``name`` (case-insensitive); None: the default model. KeyError if unknown."""
    if name is None:
        return default()
    m = _BY_NAME.get(name) or next((m for n, m in _BY_NAME.items() if n.lower() == str(name).lower()), None)
    if m is None:
        raise KeyError(f"unknown sensor model {name!r} (known: {', '.join(_BY_NAME)})")
    return m


def find(name: str | None) -> SensorModel | None:
    """:func:`get`, or None for an unknown name (another IMU, imported)."""
    try:
        return get(name) if name is not None else None
    except KeyError:
        return None


def by_product_id(prod_id: int | None) -> SensorModel:
    """The model whose PROD_ID (or alias) this is; the default model for one no model claims (its
    identification policy then reports it)."""
    return _BY_PRODUCT_ID.get(prod_id) or _BY_NAME[DEFAULT_NAME]


def identify(prod_id: int, sens_avg: int, *, where: str = "", force: bool = False,
             can_refuse: bool = True) -> list[str]:
    """The identification policy of the model ``prod_id`` names (see the module docstring)."""
    return by_product_id(prod_id).identify(prod_id, sens_avg, where=where, force=force, can_refuse=can_refuse)


def _discover() -> None:
    for mod in pkgutil.iter_modules(__path__):
        if mod.name == "model" or mod.name.startswith("_"):
            continue
        m = importlib.import_module(f"{__name__}.{mod.name}")
        if isinstance(getattr(m, "SENSOR", None), SensorModel):
            register(m.SENSOR)


_discover()
