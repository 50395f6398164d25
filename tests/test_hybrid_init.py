"""The package docstring's map from paper equation to code names only things that exist."""

from __future__ import annotations

import importlib
import pkgutil
import re

import hybrid

REF = re.compile(r":(?:func|class|meth):`~?([\w.]+)`")


def _resolve(dotted: str) -> object:
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)
        return obj
    raise ModuleNotFoundError(dotted)


def test_equation_map_references_resolve():
    doc = hybrid.__doc__
    table = doc[doc.index("Paper equation to code"):doc.index("Submodules")]
    refs = REF.findall(table)
    assert len(refs) >= 15
    for ref in refs:
        assert callable(_resolve(ref)), ref
    for eq in ("eq. 3", "eq. 8", "eq. 9", "eqs. 10-12", "eq. 13", "eq. 16", "eq. 17", "eq. 18"):
        assert eq in table, eq


def test_every_submodule_is_listed():
    doc = hybrid.__doc__
    listed = set(re.findall(r"(?m)^(\w+) : ", doc[doc.index("Submodules"):]))
    public = {m.name for m in pkgutil.iter_modules(hybrid.__path__) if not m.name.startswith("_")}
    assert public == listed
