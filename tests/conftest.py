"""Hypothesis profiles (README, "Tests and benchmarks").

* ``ci`` (what ``make test`` and ``.ci/run`` select with ``--hypothesis-profile=ci``):
  derandomized (the same examples on every run and machine), no example database, the
  failing example printed with its reproduction blob. A failure in CI is then a
  failure of the code, not of the draw.
* ``dev`` (the default without the option): random draws, the local example database
  under ``.hypothesis/`` (failures are replayed first on the next run).
* ``explore``: ``dev`` with ten times the examples of every test, for hunting
  counterexamples before a change lands (``--hypothesis-profile=explore``).

Per-test example counts are written ``max_examples=examples(N)``
(:func:`tests._hyp.examples`), so the ``explore`` profile scales them. Every
counterexample a draw ever found stays in its test as an ``@example``.
"""

from __future__ import annotations

from hypothesis import settings

# Every profile derives from hypothesis's own "default", not from whatever is loaded
# when this file runs: with a ``CI`` variable in the environment hypothesis loads its
# built-in derandomized "ci" profile first, and a profile registered without a parent
# would inherit that (the dev profile was derandomized on the CI runner).
_DEFAULT = settings.get_profile("default")
settings.register_profile("ci", parent=_DEFAULT, derandomize=True, database=None,
                          print_blob=True, deadline=None)
settings.register_profile("dev", parent=_DEFAULT, derandomize=False, deadline=None)
settings.register_profile("explore", parent=_DEFAULT, derandomize=False,
                          max_examples=1000, deadline=None)
settings.load_profile("dev")
