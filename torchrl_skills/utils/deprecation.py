"""Deprecated import paths: a module that moved keeps its old name as an alias for one release."""
from __future__ import annotations

import importlib
import warnings

__all__ = ["moved_module"]


def moved_module(namespace: dict, new: str) -> None:
    """Fill the old module's ``namespace`` with every name of module ``new`` (private ones too) and warn once.

    Call it from the old file, ``moved_module(globals(), "new.path")``, and mark the file with
    ``__deprecated_shim__ = True`` so that ``tests/test_architecture.py`` lets it import upwards and checks that no
    module of the package imports it.

    Examples:
        >>> import warnings
        >>> ns = {"__name__": "old.place"}
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     moved_module(ns, "torchrl_skills.keys")
        >>> ns["ACTION"], "moved to torchrl_skills.keys" in str(caught[0].message)
        ('action', True)
    """
    module = importlib.import_module(new)
    namespace.update({k: v for k, v in vars(module).items() if not (k.startswith("__") and k.endswith("__"))})
    namespace["__all__"] = list(getattr(module, "__all__", ()))
    warnings.warn(f"{namespace['__name__']} is deprecated: it moved to {new}; import from there",
                  DeprecationWarning, stacklevel=3)
