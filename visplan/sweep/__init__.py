"""Sweeps: thousands of seeded runs over scenarios, planners and parameters, on Dask.

``visplan sweep SPEC --out DIR`` and ``visplan sweep-report DIR`` land here; ``docs/sweeps.md``
documents the spec and the table. The parts, each imported where it is used (the package
itself imports nothing, so that ``visplan --help`` stays light):

* :mod:`visplan.sweep.spec`: the spec file, read and expanded into runs (``load_spec``);
* :mod:`visplan.sweep.example`: the worked example ``visplan sweep --help`` shows;
* :mod:`visplan.sweep.runs`: one run and its row (``execute_run``), the table's columns;
* :mod:`visplan.sweep.sandbox`: the child process that lets a time limit stop a run;
* :mod:`visplan.sweep.store`: the Parquet files in the sweep's folder (``read_rows``);
* :mod:`visplan.sweep.engine`: the Dask side (``run_sweep``, ``run_serial``);
* :mod:`visplan.sweep.report`: the markdown summary with its figures (``write_report``);
* :mod:`visplan.sweep.bench`: the engine's overhead and throughput.

``store``, ``engine``, ``report`` and ``bench`` need the ``sweep`` extra (``dask[distributed]``,
``pyarrow``, ``matplotlib``).
"""
