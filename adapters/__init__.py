"""Adapters (installed as emp_adapters): converters from a source format to schema-v1 scenes in a store.

One subpackage per source family: argoverse/ (AV1, AV2) and logs/ (your fleet logs through a column
mapping). base.py holds the converter interface (`Adapter`) and the run's report; import_loop.py the
one loop that every adapter's inputs go through (worker processes, journal, resume, status table).
Adapters are found through the `emp.adapters` entry-point group (`emp_adapters.base.discover_adapters`),
so a user's package can add `emp import <name>` without touching this project; the built-in ones use
the same path. Nothing here draws or prints: progress goes to an `on_progress(done, total)` callback.
"""
