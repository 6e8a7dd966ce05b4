"""Studies: harnesses that drive the pipeline many times; used by ``benchmarks/``, the CLI and the
tests.

- :mod:`~warp_organs.studies.sweep`: parameter sweeps over a scene (``sweep``, ``SweepResult``,
  ``load_sweep_toml``, ``sweep_cli``), with the plan in :mod:`~warp_organs.studies.sweep_plan`,
  the workers and executors in :mod:`~warp_organs.studies.sweep_exec` and the row files and
  tables in :mod:`~warp_organs.studies.sweep_table`;
- :mod:`~warp_organs.studies.fuzz`: the reader fuzz targets;
- :mod:`~warp_organs.studies.throughput`: the GPU / CPU step throughput harness (its setup and
  measuring helpers in :mod:`~warp_organs.studies.throughput_measure`, its report in
  :mod:`~warp_organs.studies.throughput_report`).

Nothing is re-exported here: ``warp_organs.studies.sweep`` stays the module (the function is
``warp_organs.studies.sweep.sweep``, or ``warp_organs.sweep`` at the package top; there is no
module ``warp_organs.sweep``).
"""
